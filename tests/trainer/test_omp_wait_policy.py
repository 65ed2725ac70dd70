"""The trainer's OpenMP threads sleep when idle (rigfit_trainer/__init__.py): torch loads under
OMP_WAIT_POLICY=PASSIVE unless the environment names a policy itself."""

import os
import subprocess
import sys

SCRIPT = ("import os, sys; import rigfit_trainer.rig_model; "
          "assert 'torch' in sys.modules; print(os.environ.get('OMP_WAIT_POLICY'))")


def _policy(**env) -> str:
    base = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run([sys.executable, "-c", SCRIPT], env={**base, **env}, capture_output=True, text=True,
                         check=True, timeout=120)
    return out.stdout.strip()


def test_torch_loads_with_a_passive_wait_policy():
    assert _policy() == "PASSIVE"


def test_a_policy_the_environment_names_is_kept():
    assert _policy(OMP_WAIT_POLICY="ACTIVE") == "ACTIVE"
