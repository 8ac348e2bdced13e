"""Simulated quadrotor plant: model integration, bounded disturbances (and, separately, its ROS node)."""

from sim_plant.disturbances import (
    COMPONENTS,
    PROFILES,
    AdversarialDisturbance,
    ConstantDisturbance,
    Disturbance,
    DisturbanceFn,
    GustDisturbance,
    NoDisturbance,
    RandomDisturbance,
    SinusoidDisturbance,
    make_disturbance,
)
from sim_plant.plant import (
    MAX_STEP_S,
    InputStatus,
    Mismatch,
    NonFiniteInputError,
    NonFiniteStateError,
    Plant,
    Trajectory,
    plant_from_config,
)

__all__ = [
    "COMPONENTS",
    "MAX_STEP_S",
    "PROFILES",
    "AdversarialDisturbance",
    "ConstantDisturbance",
    "Disturbance",
    "DisturbanceFn",
    "GustDisturbance",
    "InputStatus",
    "Mismatch",
    "NoDisturbance",
    "NonFiniteInputError",
    "NonFiniteStateError",
    "Plant",
    "RandomDisturbance",
    "SinusoidDisturbance",
    "Trajectory",
    "make_disturbance",
    "plant_from_config",
]
