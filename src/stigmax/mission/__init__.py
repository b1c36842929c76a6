"""Mission Control: the server that holds the shared pheromone field for real robots (see
docs/mission.md); the robot client, the wire messages and the durable store."""
