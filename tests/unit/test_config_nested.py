"""Nested configs (DESIGN.md section 4, Config): sub-configs by concern, one rule at every level.

A sub-config key takes a dict, merged onto that field's default, or an instance; unknown keys
and bad values are named by their path (``camera.hieght``) with the closest valid key. Cheap:
configs only, no env is stepped.
"""

from __future__ import annotations

import dataclasses
import json

import gymnasium as gym
import pytest

import diffaero_envs  # noqa: F401  (registers the ids)
from diffaero_envs.config import build_config, sub_config_dict
from diffaero_envs.registration import ENV_TABLE
from diffaero_envs.sensors.camera import CameraConfig
from diffaero_envs.sensors.imu import ImuConfig
from diffaero_envs.tasks.obstacle_avoidance import (
    ObstacleAvoidanceConfig,
    ObstacleAvoidanceRoomConfig,
    SceneConfig,
)
from diffaero_envs.tasks.position_control import PositionControlConfig
from diffaero_envs.tasks.racing_depth import RacingDepthConfig

OA = "DiffAero/ObstacleAvoidance-v0"


def test_a_dict_merges_onto_the_sub_config_defaults():
    cfg = build_config(ObstacleAvoidanceConfig, {"camera": {"height": 32, "width": 32}}, OA)
    assert cfg.camera == CameraConfig(height=32, width=32)  # the other keys keep their defaults
    assert cfg.camera.max_range == 5.0
    room = build_config(ObstacleAvoidanceRoomConfig, {"scene": {"n_boxes": 2}})
    assert room.scene == SceneConfig(preset="room", n_boxes=2)  # the room's default, not outdoor
    racing = RacingDepthConfig(camera={"height": 4})
    assert (racing.camera.height, racing.camera.max_range) == (4, 10.0)  # racing's 10 m range


def test_an_instance_is_taken_as_it_is():
    camera = CameraConfig(height=4, width=4)
    assert ObstacleAvoidanceConfig(camera=camera).camera is camera
    imu = ImuConfig(noise=False)
    assert PositionControlConfig(imu=imu).imu is imu


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"camera": {"hieght": 32}}, r"'camera\.hieght' for .*Did you mean 'height'\?"),
        ({"scene": {"n_sphere": 3}}, r"'scene\.n_sphere'.*Did you mean 'n_spheres'\?"),
        ({"imu": {"nois": False}}, r"'imu\.nois'.*Did you mean 'noise'\?"),
        ({"camera_height": 32}, r"unknown config key 'camera_height'"),  # no flat aliases
    ],
)
def test_unknown_keys_are_named_by_their_path_with_the_closest_key(overrides, match):
    with pytest.raises(TypeError, match=match):
        build_config(ObstacleAvoidanceConfig, overrides, OA)
    if "." in match:  # built directly, a sub-config dict gets the same check
        with pytest.raises(TypeError, match=match.replace(" for .*", ".*")):
            ObstacleAvoidanceConfig(**overrides)


@pytest.mark.parametrize(
    "overrides, error, match",
    [
        ({"camera": {"height": 0}}, ValueError, r"^camera\.height must be an integer >= 1"),
        ({"camera": {"normalize": "no"}}, TypeError, r"^camera\.normalize must be True or"),
        ({"lidar": {"elevation_min_deg": 30.0}}, ValueError, r"^lidar\.elevation_min_deg"),
        ({"imu": {"gyro_noise_std": -1.0}}, ValueError, r"^imu\.gyro_noise_std must be"),
        ({"relpos": {"k": 0}}, ValueError, r"^relpos\.k must be"),
        ({"scene": {"preset": "rom"}}, ValueError, r"^scene\.preset must be one of .*'room'"),
        ({"scene": {"n_spheres": -1}}, ValueError, r"^scene\.n_spheres must be"),
        ({"camera": 32}, TypeError, r"^camera must be a dict of CameraConfig options"),
    ],
)
def test_bad_values_are_named_by_their_path(overrides, error, match):
    with pytest.raises(error, match=match):
        ObstacleAvoidanceConfig(**overrides)


def test_make_vec_takes_a_sub_config_dict():
    env = gym.make_vec(OA, num_envs=2, camera={"height": 32, "width": 32})
    try:
        assert env.single_observation_space["perception"].shape == (1, 32, 32)
    finally:
        env.close()


@pytest.mark.parametrize("env_id", sorted(ENV_TABLE))
def test_configs_are_frozen_and_round_trip_through_a_nested_dict(env_id):
    """Every task config: frozen all the way down, no flat sensor keys, and the nested dict of
    a config (what the ONNX contract records) builds the same config again."""
    cfg = ENV_TABLE[env_id].config_cls()
    names = [f.name for f in dataclasses.fields(cfg)]
    flat = [n for n in names if n.startswith(("camera_", "lidar_", "relpos_"))]
    flat += [n for n in names if n.startswith("imu_") and n != "imu_in_obs"]
    assert flat == []
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.imu.noise = False  # type: ignore[misc]
    again = build_config(type(cfg), sub_config_dict(cfg), env_id)
    assert again == cfg
    # through JSON, as the ONNX contract stores it (tuples come back as lists)
    stored = json.loads(json.dumps(sub_config_dict(cfg)))
    assert stored["imu"] == dataclasses.asdict(cfg.imu)
    loaded = build_config(type(cfg), stored, env_id)
    assert json.loads(json.dumps(sub_config_dict(loaded))) == stored
