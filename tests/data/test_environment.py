"""cpn_data.environment: what a measurement ran on, and its fingerprint."""
from cpn_data import environment


def test_describe_names_the_machine_and_the_packages():
    desc = environment.describe()
    assert set(desc) == {"python", "system", "machine", "cpu", "packages"}
    assert set(desc["packages"]) == set(environment.PACKAGES)
    import numpy
    import torch

    assert desc["packages"]["numpy"] == numpy.__version__ and desc["packages"]["torch"] == torch.__version__
    assert desc["cpu"]  # never empty: /proc/cpuinfo's model, or platform's answer


def test_fingerprint_is_stable_and_changes_with_any_version_or_cpu():
    desc = environment.describe()
    fp = environment.fingerprint()
    assert len(fp) == 12 and int(fp, 16) >= 0 and fp == environment.fingerprint(environment.describe())
    desc["packages"]["pybullet"] = "0.0.1"
    assert environment.fingerprint(desc) != fp
    other = environment.describe()
    other["cpu"] += " (another stepping)"
    assert environment.fingerprint(other) != fp
    assert environment.describe()["packages"]["pybullet"] != "0.0.1"  # callers get a copy, not the cached dict
