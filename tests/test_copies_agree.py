"""The four scripts copy shared code on purpose (CleanRL style); this proves the copies agree: the network code that
reads a checkpoint is the same source everywhere, and the robot constants (joint order, default pose, tracked and
evaluation bodies, motor table) are the same values; the two trainers' resume rule is the same source; the scripts
that render choose their GL backend in the same words."""
import inspect

import numpy as np
import pytest

import yahmp_deploy
import yahmp_eval
import yahmp_motions
import yahmp_ppo
import yahmp_teacher_student

SCRIPTS = [yahmp_eval, yahmp_deploy, yahmp_teacher_student]


@pytest.mark.parametrize("mod", SCRIPTS, ids=lambda m: m.__name__)
@pytest.mark.parametrize("name", ["Normalizer", "conv1d_time_major", "temporal_conv_net", "HistoryEncoder",
                                  "FutureEncoder", "mlp", "Actor"])
def test_network_code_is_the_same_source(mod, name):
    assert inspect.getsource(getattr(mod, name)) == inspect.getsource(getattr(yahmp_ppo, name))


@pytest.mark.parametrize("mod", SCRIPTS, ids=lambda m: m.__name__)
def test_robot_constants_agree(mod):
    assert list(mod.JOINT_NAMES) == list(yahmp_ppo.JOINT_NAMES)
    np.testing.assert_array_equal(np.asarray(mod.DEFAULT_JOINT_POS, np.float32), yahmp_ppo.DEFAULT_JOINT_POS)
    for const in ["TRACKED_BODIES", "EVAL_BODIES", "MOTORS"]:
        if hasattr(mod, const):
            assert getattr(mod, const) == getattr(yahmp_ppo, const), const


@pytest.mark.parametrize("name", ["typed_fields", "resume_flags", "check_mode_flags", "check_writable", "StopSignals"])
def test_the_trainers_resume_rule_is_the_same_source(name):
    assert inspect.getsource(getattr(yahmp_teacher_student, name)) == inspect.getsource(getattr(yahmp_ppo, name))


RENDERERS = [yahmp_eval, yahmp_motions, yahmp_teacher_student]  # the scripts that render offscreen, as yahmp_ppo.py


@pytest.mark.parametrize("mod", RENDERERS, ids=lambda m: m.__name__)
@pytest.mark.parametrize("name", ["_gl_context", "gl_probe", "offscreen_backend", "choose_gl", "gl_help",
                                  "_offscreen_gl"])
def test_the_gl_choice_is_the_same_source(mod, name):
    """Every script that renders chooses its offscreen GL backend (MUJOCO_GL) in the same words, and does so before
    it imports mujoco (which reads MUJOCO_GL then)."""
    assert inspect.getsource(getattr(mod, name)) == inspect.getsource(getattr(yahmp_ppo, name))
    source = inspect.getsource(mod)
    assert "\nchoose_gl()\nimport mujoco  # noqa: E402\n" in source
    assert source.index("\nchoose_gl()\n") < source.index("\nimport mujoco")


@pytest.mark.parametrize("name", ["spawn_pool", "_raise_stop"])
def test_the_worker_pools_and_stops_are_the_same_source(name):
    """yahmp_eval.py (--sim mujoco) and yahmp_motions.py convert start their spawn workers alike (born ignoring
    SIGINT, a SIGTERM during the start waits for the pool) and end alike on SIGTERM."""
    assert inspect.getsource(getattr(yahmp_eval, name)) == inspect.getsource(getattr(yahmp_motions, name))
