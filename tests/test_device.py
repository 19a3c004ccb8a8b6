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


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU (the step's CUDA graphs)")
def test_step_graphs_replay_the_eager_step():
    """With --step-graphs on a GPU the step's torch parts run as CUDA graphs from the third step on; with nothing
    random that is kept (no domain randomization, no episode ending in these 20 steps) their outputs equal the eager
    step's bit for bit, and the sampler still counts the steps."""
    def rollout(graphs: bool):
        yahmp_ppo.seed_everything(3)
        env = yahmp_ppo.TrackingEnv(yahmp_ppo.Args(num_envs=64, device="cuda", domain_rand=False, step_graphs=graphs))
        gen = torch.Generator(device=env.device).manual_seed(0)
        out = []
        for _ in range(20):
            action = 0.1 * torch.randn(64, 29, device=env.device, generator=gen)
            obs, critic, reward, terminated, truncated, _ = env.step(action)
            out.append((obs, critic, reward, terminated | truncated))
        return env, out

    graphed, a = rollout(True)
    eager, b = rollout(False)
    assert graphed.step_graphs and not eager.step_graphs
    assert graphed.sampler.steps_since_refresh == eager.sampler.steps_since_refresh == 20
    for t, (x, y) in enumerate(zip(a, b)):
        assert not y[3].any(), "an episode ended: pick a quieter setting for this test"
        for u, v in zip(x, y):
            assert torch.equal(u, v), t
    assert a[5][0].data_ptr() != a[6][0].data_ptr()  # the caller's own tensors, not the graphs' static outputs


@pytest.mark.parametrize("mod", SCRIPTS, ids=lambda m: m.__name__)
def test_step_graphs_need_a_gpu(mod):
    with pytest.raises(SystemExit, match="--step-graphs captures CUDA graphs"):
        mod.validate(mod.Args(step_graphs=True, device="cpu"))
