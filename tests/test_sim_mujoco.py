"""--sim mujoco (C MuJoCo over a thread pool, MujocoWorlds) against MuJoCo Warp: the same TrackingEnv code above the
physics must see the same state, so the same observations, rewards and terminations."""
import numpy as np
import pytest
import torch

import yahmp_ppo as Y

CLIP = str(Y.ROOT / "assets" / "motions" / "squat_slow.npz")
FRAMES = [0, 90, 200, 330]  # standing, going down, deepest, coming up


def make_env(sim: str, **kw) -> Y.TrackingEnv:
    torch.manual_seed(0)
    env = Y.TrackingEnv(Y.Args(num_envs=len(FRAMES), device="cpu", sim=sim, motions=CLIP, **kw))
    env.frame.copy_(torch.tensor(FRAMES))
    env.set_state_to_reference()
    env.qacc_warmstart.zero_()
    env._fill_history(torch.ones(env.N, dtype=torch.bool))
    return env


def contacts_per_world(env: Y.TrackingEnv) -> torch.Tensor:
    n = int(env.nacon[0])
    return torch.bincount(env.con_world[:n].long(), minlength=env.N)


def test_same_observations_rewards_terminations_as_warp():
    """4 worlds on the reference state of a squat (4 phases), 25 control steps (0.5 s) of the same actions (std 0.1
    around the reference) under both backends, with the full nominal randomization on: per-world foot friction and
    torso COM, observation noise, pushes, and hand forces (which read qfrc_bias, xaxis, xanchor, xipos); the torch
    RNG is reseeded per step so both draw the same noise, pushes and hand-force events.

    A world is compared while both backends found the same number of contacts in it at every step so far: a contact
    at the detection margin that one backend finds and the other does not (float32 vs float64 distances) is a
    bifurcation of the physics, not a difference of the code (measured with std 0.3 actions: one new contact changed
    a world's joint velocities by 0.7 rad/s within a step); at least 3 of the 4 worlds must stay compared (measured
    here: 3).

    Tolerances, from what this test measures on the compared worlds (max over steps and worlds; Warp float32 vs C
    MuJoCo float64 inside a step, float32 between steps): the reference state's positions and orientations agree to
    2.4e-7 (float32 rounding); over 25 steps with contacts, pushes and hand forces the actor and critic inputs differ
    by 4.4e-4 (joint velocities: Warp's float32 solver and MuJoCo's float64 one, 10 Newton iterations, converge to
    slightly different forces), rewards by 3.4e-7 (of ~0.1 per step) and foot contact forces by 0.09 N (of ~250
    N). We assert about 10x these (the trajectories drift apart slowly), and identical terminations and time-outs."""
    kw = dict(hand_force=True)
    ew, em = make_env("warp", **kw), make_env("mujoco", **kw)
    assert not torch.equal(em.friction, torch.full_like(em.friction, em.friction[0]))  # per-world friction drawn
    torch.testing.assert_close(ew.friction, em.friction, rtol=0, atol=0)
    torch.testing.assert_close(ew.body_ipos, em.body_ipos, rtol=0, atol=0)  # per-world torso COM
    for k in ["xpos", "xquat", "cvel", "subtree_com", "xipos", "xaxis", "xanchor"]:
        torch.testing.assert_close(getattr(em, k), getattr(ew, k), rtol=0, atol=1e-6, msg=k)
    g = torch.Generator().manual_seed(1)
    worst = {"obs": 0.0, "critic": 0.0, "reward": 0.0, "foot_force": 0.0}
    same = torch.ones(ew.N, dtype=torch.bool)
    for t in range(25):
        a = 0.1 * torch.randn(len(FRAMES), 29, generator=g)
        torch.manual_seed(100 + t)
        ow = ew.step(a)
        torch.manual_seed(100 + t)
        om = em.step(a)
        same &= contacts_per_world(ew) == contacts_per_world(em)
        for name, i in [("obs", 0), ("critic", 1), ("reward", 2)]:
            worst[name] = max(worst[name], float((ow[i] - om[i])[same].abs().max()))
        ff = float((ew.foot_force - em.foot_force)[same].abs().max())
        worst["foot_force"] = max(worst["foot_force"], ff)
        for i in (3, 4):  # terminated, truncated
            assert torch.equal(ow[i][same], om[i][same]), (t, i)
        assert torch.equal(ew.frame[same], em.frame[same])
    print(worst, "compared worlds", same.tolist())
    assert int(same.sum()) >= 3, same
    assert ew.hf_force.abs().sum() > 0  # hand forces were applied
    assert float(em.foot_force[..., 2].abs().max()) > 100.0  # feet in contact (the compared forces are not zero)
    assert worst["obs"] < 4e-3 and worst["critic"] < 4e-3, worst
    assert worst["reward"] < 1e-5, worst
    assert worst["foot_force"] < 2.0, worst


def test_statistics_and_resets_under_mujoco():
    """The statistics TrackingEnv reads from the backend: contacts per world (packed in Warp's pooled layout: feet
    on the floor give 28 contacts of 14 capsules x 2 points... at least some), no overflow, no NaN; a world put in a
    NaN state is reset and counted."""
    env = make_env("mujoco", domain_rand=False)
    for _ in range(3):
        env.step(torch.zeros(env.N, 29))
    s = env.read_stats()
    assert s["env/contacts_per_world"] >= 8, s
    assert s["env/nan_resets"] == 0 and s["env/overflow_resets"] == 0, s
    c = env.cpu_worlds.d.contact
    n = int(env.nacon[0])
    assert n == int(env.cpu_worlds.ncon.sum()) and np.all(np.diff(c.worldid[:n]) >= 0)  # world order
    env.qvel[1, 0] = float("nan")
    env.step(torch.zeros(env.N, 29))
    s = env.read_stats()
    assert s["env/nan_resets"] == 1, s
    assert torch.isfinite(env.qpos).all() and torch.isfinite(env.xpos).all()


def test_mujoco_sim_refuses_cuda():
    with pytest.raises(SystemExit, match="--sim mujoco runs on the CPU"):
        Y.TrackingEnv(Y.Args(num_envs=2, device="cuda", sim="mujoco", motions=CLIP))


def test_diverged_world_is_reset_every_time():
    """MuJoCo resets a diverged world to qpos0 itself (and restarts its warning counters): every divergence, not only
    the first, must reach the env as a NaN state, i.e. a counted reset."""
    env = make_env("mujoco", domain_rand=False)
    for k in range(3):
        env.qvel[2, 6] = float("inf")
        env.step(torch.zeros(env.N, 29))
        assert env.read_stats()["env/nan_resets"] == 1, k
