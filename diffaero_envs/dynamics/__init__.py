"""TEMPORARY shim (lead); the quadrotor helper replaces this file."""
from diffaero_envs.dynamics.point_mass import ContinuousPointMass, DiscretePointMass

MODELS = {"pmc": ContinuousPointMass, "pmd": DiscretePointMass}


def make_dynamics(name, config):
    return MODELS[name](config)
