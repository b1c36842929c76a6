"""Mission Control: the server that holds the shared pheromone field for real robots."""
