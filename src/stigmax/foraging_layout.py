"""The ``foraging-v0`` observation layout, without JAX: shared by the scenario and the robot runtime.

The robot builds the simulator's observation from real sensors (:mod:`stigmax.robot.runtime`); both
read the feature order from here, so the two cannot drift apart. It sits outside ``scenarios/``,
where every module registers an env.
"""

from __future__ import annotations

OBS_FEATURES: tuple[str, ...] = (
    "carrying",
    "pheromone_left",
    "pheromone_centre",
    "pheromone_right",
    "pheromone_here",
    "food_bearing_sin",
    "food_bearing_cos",
    "food_proximity",
    "food_density",
    "nest_bearing_sin",
    "nest_bearing_cos",
    "nest_distance",
    "at_nest",
    "ray_m60",
    "ray_m30",
    "ray_0",
    "ray_p30",
    "ray_p60",
    "neighbours",
    "nearest_neighbour",
    "collided",
    "linear_speed",
    "angular_speed",
)
