"""The user's ROS environment is kept: ROS_DOMAIN_ID and the discovery range (issue 14).

The test run and the demo claim a free domain id and keep DDS on this machine only when the
user has not chosen; each case runs the claim in a fresh interpreter with a given environment.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from conftest import DOMAIN_ID, ROOT
from needle_planner.nodes import dds_isolation
from needle_planner.nodes.dds_isolation import DOMAIN_IDS

#: True when this test session claimed its domain (the user had not set one)
CLAIMED_HERE = bool(dds_isolation._held)

CLAIM = ("import os; from needle_planner.nodes.dds_isolation import claim_domain_id; "
         "d = claim_domain_id(); print(d, os.environ['ROS_DOMAIN_ID'], "
         "os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'])")


def _claim(**env: str) -> list[str]:
    base = {k: v for k, v in os.environ.items()
            if k not in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}
    base.update(env)
    base["PYTHONPATH"] = os.pathsep.join([str(ROOT), base.get("PYTHONPATH", "")])
    out = subprocess.run([sys.executable, "-c", CLAIM], env=base, capture_output=True,
                         text=True, timeout=60, check=True)
    return out.stdout.split()


@pytest.mark.parametrize("value", ["57", "0", "101"])
def test_a_users_domain_id_is_kept(value):
    assert _claim(ROS_DOMAIN_ID=value)[:2] == [value, value]


def test_a_users_discovery_range_is_kept():
    assert _claim(ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET")[2] == "SUBNET"
    assert _claim(ROS_DOMAIN_ID="57", ROS_AUTOMATIC_DISCOVERY_RANGE="SYSTEM_DEFAULT") == [
        "57", "57", "SYSTEM_DEFAULT"]


def test_unset_the_run_claims_a_free_domain_on_localhost():
    domain, exported, scope = _claim()
    assert int(domain) in DOMAIN_IDS and exported == domain and scope == "LOCALHOST"
    if CLAIMED_HERE:  # this session holds its own claim: a second run gets another id
        assert int(domain) != DOMAIN_ID


def test_make_and_env_sh_keep_a_users_range():
    text = (ROOT / "Makefile").read_text(encoding="utf-8")
    assert "export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST" in text
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET", ROS_DOMAIN_ID="57")
    out = subprocess.run(
        ["bash", "-c", f"source {ROOT}/scripts/env.sh && echo $ROS_DOMAIN_ID "
                       "$ROS_AUTOMATIC_DISCOVERY_RANGE"],
        env=env, capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.split() == ["57", "SUBNET"]
