"""--sim warp agrees with --sim mujoco on a short clip (Warp on CPU, a few worlds; first compile ~25 s, cached)."""
import numpy as np
import pytest

import yahmp_eval as E
from test_eval import make_clip, nominal_meta, save_ckpt

wp = pytest.importorskip("warp")
pytest.importorskip("mujoco_warp")


def test_warp_agrees_with_mujoco_on_a_short_clip(tmp_path):
    wp.config.quiet = True
    m = E.load_model()
    clips = [make_clip(m, T=26), make_clip(m, T=16, seed=1)]  # padded and frozen: two lengths
    pol = E.TorchPolicy(save_ckpt(tmp_path / "p.pt", nominal_meta(), seed=5))
    recs = E.rollout_warp(m, clips, pol, pol.meta, "cpu")
    ids = E.eval_body_ids(m)
    for clip, rw in zip(clips, recs):
        rm = E.rollout_mujoco(m, clip, pol, pol.meta)
        a, b = E.clip_metrics(rw, clip, ids), E.clip_metrics(rm, clip, ids)
        assert a["success"] == b["success"] and a["fail_step"] == b["fail_step"] and a["flag"] == b["flag"] == ""
        for k in E.METRICS:
            assert a[k] == pytest.approx(b[k], rel=2e-2, abs=2e-3), (k, a[k], b[k])
        np.testing.assert_allclose(rw["qpos"], rm["qpos"], atol=2e-3)
