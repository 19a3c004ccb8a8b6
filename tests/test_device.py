"""The GPU-only set-up of the two trainers (device name, the torch/Warp shared stream), run on a CPU machine with
torch.cuda mocked: `torch.cuda.set_device(torch.device("cuda"))` raised on the first GPU run, before any step."""
import types

import pytest
import torch

import yahmp_ppo
import yahmp_teacher_student

SCRIPTS = [yahmp_ppo, yahmp_teacher_student]


@pytest.mark.parametrize("mod", SCRIPTS, ids=lambda m: m.__name__)
def test_resolve_device_gives_an_index(mod):
    assert mod.resolve_device("cuda") == torch.device("cuda", 0)
    assert mod.resolve_device("cuda:3") == torch.device("cuda", 3)
    assert mod.resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(SystemExit, match="not a device"):
        mod.resolve_device("gpu0")
    with pytest.raises(SystemExit, match="only cuda"):
        mod.resolve_device("meta")


@pytest.mark.parametrize("mod", SCRIPTS, ids=lambda m: m.__name__)
def test_share_cuda_stream_calls_torch_with_an_indexed_device(mod, monkeypatch):
    calls = {}

    def set_device(dev):  # the real one: "Expected a torch.device with a specified index or an integer"
        if isinstance(dev, torch.device) and dev.index is None:
            raise ValueError(f"Expected a torch.device with a specified index or an integer, but got:{dev}")
        calls["set_device"] = dev

    class ExternalStream:
        def __init__(self, stream_ptr, device=None):
            calls["stream"] = (stream_ptr, device)

    monkeypatch.setattr(torch.cuda, "set_device", set_device)
    monkeypatch.setattr(torch.cuda, "ExternalStream", ExternalStream)
    monkeypatch.setattr(torch.cuda, "set_stream", lambda s: calls.__setitem__("set_stream", s))
    fake_wp = types.SimpleNamespace(get_stream=lambda name: calls.__setitem__("wp_name", name)
                                    or types.SimpleNamespace(cuda_stream=1234))
    mod.share_cuda_stream(fake_wp, mod.resolve_device("cuda"))
    assert calls["set_device"] == torch.device("cuda", 0)
    assert calls["wp_name"] == "cuda:0"
    assert calls["stream"] == (1234, torch.device("cuda", 0))
    assert isinstance(calls["set_stream"], ExternalStream)
    with pytest.raises(ValueError):  # the mock is faithful: the old call fails on it
        set_device(torch.device("cuda"))


GPU = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU (CUDA graphs)")


@GPU
@pytest.mark.parametrize("envs", [64, 1024])
def test_cuda_graphs_replay_the_eager_code(envs):
    """With --cuda-graphs (the default on CUDA) the step's torch parts, the rollout policy and the PPO update's
    mini-batch step run as CUDA graphs: from one saved state, each graphed output is within the spread of two eager
    runs from that state (check_cuda_graphs, what --benchmark-compare runs first; the GPU physics is not deterministic
    from run to run, so bit-for-bit equality is no premise). tests/test_ppo.py shows on the CPU that the same check
    fails a capture that replays stale inputs."""
    r = yahmp_ppo.check_cuda_graphs(yahmp_ppo.Args(num_envs=envs, device="cuda", motions="assets/motions"))
    print(r)
    assert r["env_step_graphs_captured"] and r["policy_graphs_captured"] and r["ppo_update_graph_captured"], r
    assert r["passed"], r


@GPU
def test_graphed_step_returns_the_callers_own_tensors():
    env = yahmp_ppo.TrackingEnv(yahmp_ppo.Args(num_envs=64, device="cuda", domain_rand=False, cuda_graphs=True))
    out = [env.step(torch.zeros(64, 29, device=env.device))[0] for _ in range(6)]
    assert env.step_graphs and env.sampler.steps_since_refresh == 6
    assert out[4].data_ptr() != out[5].data_ptr()  # not the graphs' static outputs


@GPU
@pytest.mark.parametrize("mod", SCRIPTS, ids=lambda m: m.__name__)
def test_short_gpu_run_with_graphs(mod, tmp_path):
    """A few nominal iterations on the GPU with every CUDA graph (env step, rollout policy, PPO update) replayed."""
    mod.main(mod.Args(num_envs=256, iterations=4, device="cuda", cuda_graphs=True, run_dir=str(tmp_path / "r"),
                      motions="assets/motions",
                      **({"stage": "teacher"} if mod is yahmp_teacher_student else {})))
