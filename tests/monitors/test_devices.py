"""The device-independent parts of the monitors, on the CPU: random numbers are drawn on the CPU in
float32 whatever the policy's device or torch's default device, then moved to the policy's device and
dtype. (The GPU path itself, factors on CUDA, the batched pass, the async side stream, ran on no GPU
here: docs/benchmark.md says so.)"""

import torch
from torch import nn

from pfd_gym.perturb.lowrank import episode_generator, sample_factors


def _draw(layer):
    return sample_factors(layer, num_perturbed=2, rank=3, sigma=0.1, generator=episode_generator(0, 4))


def test_factors_are_drawn_on_the_cpu_and_cast_to_the_layers_dtype():
    torch.manual_seed(0)
    layer = nn.Linear(6, 5)
    A, B = _draw(layer)
    assert (A.shape, B.shape, A.dtype, A.device.type) == ((2, 5, 3), (2, 6, 3), torch.float32, "cpu")
    A64, B64 = _draw(layer.to(torch.float64))
    assert A64.dtype == B64.dtype == torch.float64
    torch.testing.assert_close(A64, A.double(), rtol=0, atol=0)  # the same float32 numbers, cast
    torch.testing.assert_close(B64, B.double(), rtol=0, atol=0)


def test_a_default_device_changes_no_draw():
    """torch.set_default_device("cuda") is a common habit on GPU machines; the factors, the Sampling
    monitor's extra noise and the replayed inference noise must still come from the CPU generator."""
    from pfd_gym.monitors.sampling import Sampling

    torch.manual_seed(0)
    layer = nn.Linear(6, 5)
    A, B = _draw(layer)
    sampler = Sampling.__new__(Sampling)  # only its noise stream: no policy needed
    sampler.num_samples, sampler._generators, sampler._episodes = 3, [episode_generator(1, 0)], [0]
    z0 = torch.zeros(1, 4, 2)
    noise = sampler.extra_noise(z0)
    torch.set_default_device("meta")  # any tensor made without a device lands where it has no data
    try:
        A2, B2 = _draw(layer)
        sampler._generators = [episode_generator(1, 0)]
        noise2 = sampler.extra_noise(z0)
    finally:
        torch.set_default_device(None)
    torch.testing.assert_close(A2, A, rtol=0, atol=0)
    torch.testing.assert_close(B2, B, rtol=0, atol=0)
    torch.testing.assert_close(noise2, noise, rtol=0, atol=0)
