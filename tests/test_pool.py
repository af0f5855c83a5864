"""harsim.envs.seeds and harsim.envs.pool: seed splits, the on-disk scenario pool (cache folders: test_paths.py)."""

from __future__ import annotations

import numpy as np
import pytest

from harsim.envs import pool, seeds
from harsim.envs.scenario import Transitions, draw_scenario
from harsim.envs.simulation import simulate


def test_splits_are_disjoint_and_checked():
    r = list(seeds.SPLITS.values())
    assert all(a.stop <= b.start for a, b in zip(r, r[1:]))
    assert seeds.split_of(0) == "train" and seeds.split_of(1_000_000) == "validation"
    assert seeds.split_of(2_999_999) == "test"
    with pytest.raises(ValueError, match="outside"):
        seeds.split_of(3_000_000)
    assert seeds.split_seeds("test", 3) == [2_000_000, 2_000_001, 2_000_002]
    assert seeds.check_split(seeds.split_seeds("validation", 5, offset=10)) == "validation"
    with pytest.raises(ValueError, match="straddle"):
        seeds.check_split([999_999, 1_000_000])
    with pytest.raises(ValueError, match="expected seeds of the test split"):
        seeds.check_split([5], "test")
    with pytest.raises(ValueError, match="do not fit"):
        seeds.split_seeds("train", 10, offset=999_995)


def test_pool_hit_equals_miss_and_matches_simulate(tmp_path):
    tr = Transitions(fall_probability=0.0)
    a = pool.scenario_pool([3, 4], duration_s=6.0, transitions=tr, workers=1, progress=False, directory=tmp_path)
    files = sorted(tmp_path.glob("*.npz"))
    assert len(files) == 2
    b = pool.scenario_pool([3, 4], duration_s=6.0, transitions=tr, workers=1, progress=False, directory=tmp_path)
    for x, y in zip(a, b):
        assert np.array_equal(x.sequence.positions, y.sequence.positions)
        assert np.array_equal(x.sequence.confidence, y.sequence.confidence)
        assert list(x.sequence.labels) == list(y.sequence.labels)
        assert x.sequence.meta == y.sequence.meta
        assert x.qpos.shape == (x.sequence.n_frames, 0)
    ref = simulate(draw_scenario(4, duration_s=6.0, transitions=tr))
    assert np.allclose(b[1].sequence.positions, ref.sequence.positions, atol=1e-6)
    assert list(b[1].sequence.labels) == [str(v) for v in ref.sequence.labels]


def test_pool_rewrites_damaged_files_and_keeps_qpos(tmp_path):
    tr = Transitions(fall_probability=0.0)
    (a,) = pool.scenario_pool([9], duration_s=4.0, transitions=tr, workers=1, progress=False, directory=tmp_path)
    (f,) = tmp_path.glob("*.npz")
    f.write_bytes(b"not a zip file")
    (b,) = pool.scenario_pool([9], duration_s=4.0, transitions=tr, workers=1, progress=False, directory=tmp_path)
    assert np.array_equal(a.sequence.positions, b.sequence.positions)
    (c,) = pool.scenario_pool([9], duration_s=4.0, transitions=tr, workers=1, progress=False, directory=tmp_path,
                              keep_qpos=True)
    assert c.qpos.shape[0] == c.sequence.n_frames and c.qpos.shape[1] > 7


def test_pool_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="seeds must be ints"):
        pool.scenario_pool([-1], directory=tmp_path, progress=False)
    with pytest.raises(ValueError, match="noise"):
        pool.scenario_pool([1], noise=float("nan"), directory=tmp_path, progress=False)
    with pytest.raises(ValueError, match="workers"):
        pool.scenario_pool([1], workers=0, directory=tmp_path, progress=False, duration_s=3.0)
