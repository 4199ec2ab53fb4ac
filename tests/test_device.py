"""hew.device's host-to-device helpers: values arrive intact on every device, nothing is copied
that is already there, constants are built once."""

import numpy as np
import torch

from hew.device import device_constant, to_device


def test_to_device_moves_values_intact(device, rng):
    dev = torch.device(device)
    host = rng.standard_normal((4, 3)).astype(np.float32)
    for value in (host, host.tolist(), torch.from_numpy(host)):
        t = to_device(value, dev)
        assert t.device.type == dev.type
        np.testing.assert_array_equal(t.cpu().numpy(), host)
    t = to_device(host, dev, torch.float64)
    assert t.dtype == torch.float64
    np.testing.assert_array_equal(t.cpu().numpy(), host.astype(np.float64))
    assert float(to_device(2.5, dev)) == 2.5
    there = torch.from_numpy(host).to(dev)
    assert to_device(there, dev) is there  # already on the device: not copied


def test_device_constant_built_once(device, rng):
    calls = []
    value = rng.standard_normal(5)

    def build():
        calls.append(1)
        return torch.as_tensor(value, device=device)

    name = ("test_constant", float(value[0]))
    a = device_constant(name, device, build)
    b = device_constant(name, device, build)
    assert a is b and len(calls) == 1
    np.testing.assert_array_equal(a.cpu().numpy(), value)


def test_one_device_name_mapping(device, monkeypatch):
    """hew.device holds the one mapping between Warp's and torch's device names, both ways, and
    a CUDA device asked of a CPU build of torch is refused with what to do."""
    import pytest

    from hew import HewError
    from hew.device import DeviceError, resolve_device, torch_device, warp_alias

    t = torch_device(device)
    assert t == torch.device(resolve_device(device).alias)
    assert warp_alias(t) == warp_alias(torch.zeros(1, device=t)) == resolve_device(device).alias
    assert warp_alias(torch.device("cuda")) == "cuda:0" and warp_alias("cpu") == "cpu"
    assert torch_device().type == ("cuda" if torch.cuda.is_available()
                                   and resolve_device().is_cuda else "cpu")
    if resolve_device(device).is_cuda:
        monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
        with pytest.raises(DeviceError, match="CUDA build of torch.*--device cpu") as err:
            torch_device(device)
        assert isinstance(err.value, HewError) and isinstance(err.value, ValueError)
        assert torch_device().type == "cpu"
