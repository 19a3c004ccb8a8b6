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
