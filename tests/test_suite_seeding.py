"""The suite's own determinism: every test's random draws are seeded (``conftest.py``,
``seeded_randomness``), the same on every run, and the seed is printed when a test fails.

A throw-away test file is run by pytest in a subprocess, twice, with this folder's conftest."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

PROBE = '''
import random
import numpy as np
import cdsm_casadi as cd


def test_draws():
    a = np.random.default_rng().normal(size=3)          # unseeded on purpose
    b = cd.Sphere().random_point()                       # the library's rng=None default
    print("DRAWS", repr(np.r_[a, b, np.random.rand(), random.random()].tolist()))
    assert False, "fails on purpose"
'''


def _run(tmp_path, env_seed=None):
    env = dict(os.environ)
    env.pop("CDSM_TEST_SEED", None)
    if env_seed is not None:
        env["CDSM_TEST_SEED"] = str(env_seed)
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider",
                          str(tmp_path / "test_probe.py")], capture_output=True, text=True,
                         cwd=tmp_path, env=env, timeout=300)
    text = out.stdout + out.stderr
    draws = re.search(r"DRAWS (\[.*\])", text)
    seed = re.search(r"random seed -+\n(\d+) \(", text)
    assert out.returncode == 1 and draws and seed, text[-3000:]
    return draws.group(1), int(seed.group(1))


def test_random_draws_are_seeded_and_the_seed_is_printed(tmp_path):
    shutil.copy(HERE / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_probe.py").write_text(PROBE)
    d1, s1 = _run(tmp_path)
    d2, s2 = _run(tmp_path)
    assert (d1, s1) == (d2, s2), "two runs of the same test drew different numbers"
    d3, s3 = _run(tmp_path, env_seed=12345)
    assert s3 == s1 ^ 12345 and d3 != d1, "CDSM_TEST_SEED does not change the draws"
