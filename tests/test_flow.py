from __future__ import annotations

import torch

from enfold.models.flow import FlowSchedule, add_noise, euler_sample, shift_sigmas, velocity_target


def test_shift_keeps_endpoints_and_moves_mass_to_high_noise():
    sigmas = torch.tensor([0.0, 0.25, 0.5, 1.0])
    shifted = shift_sigmas(sigmas, 5.0)
    assert shifted[0] == 0 and shifted[-1] == 1
    assert torch.all(shifted[1:3] > sigmas[1:3])


def test_training_sigmas_are_the_discrete_shifted_levels():
    schedule = FlowSchedule(num_train_timesteps=1000, shift=5.0)
    sigmas = schedule.sample_training_sigmas(4096, "cpu", torch.Generator().manual_seed(0))
    levels = shift_sigmas(torch.arange(1, 1001) / 1000.0, 5.0)
    assert torch.isin(sigmas, levels).all()
    assert sigmas.min() > 0 and sigmas.max() <= 1
    assert sigmas.median() > 0.7  # shift 5 puts most training at high noise


def test_euler_with_the_exact_velocity_transports_noise_to_data():
    x0 = torch.randn(3, 32, 7)
    noise = torch.randn(3, 32, 7)
    assert torch.allclose(add_noise(x0, noise, torch.ones(3)), noise)
    # on the straight path the velocity is constant, so 10 Euler steps land exactly on x0
    result = euler_sample(lambda x, s: velocity_target(x0, noise), noise, FlowSchedule().inference_sigmas(10))
    assert torch.allclose(result, x0, atol=1e-5)
