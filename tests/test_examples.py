"""The examples run and show what they claim."""

import importlib.util
from pathlib import Path

from torchrl.envs.utils import check_env_specs

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_shield_on_a_custom_env_with_its_own_keys():
    example = load("custom_env_shield")
    check_env_specs(example.Robots(4))
    check_env_specs(example.shielded(4))
    unshielded, shielded = example.main(num_envs=16)
    assert unshielded > 100 and shielded == 0
