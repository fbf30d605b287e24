import pytest
import torch
from denoising_diffusion_pytorch import denoising_diffusion_pytorch as ddp

from anomsynth.diffusion.noise_schedule import (
    NoiseSchedule,
    alpha_bar_at,
    eps_from_x0,
    make_betas,
    v_from_eps_x0,
    x0_from_eps,
    x0_from_v,
)
from anomsynth.errors import AnomsynthError


@pytest.mark.parametrize("kind, reference", [
    ("sigmoid", ddp.sigmoid_beta_schedule), ("cosine", ddp.cosine_beta_schedule), ("linear", ddp.linear_beta_schedule),
])
@pytest.mark.parametrize("timesteps", [1000, 250])
def test_schedules_match_denoising_diffusion_pytorch(kind, reference, timesteps):
    ours = make_betas(kind, timesteps)
    assert ours.shape == (timesteps,)
    torch.testing.assert_close(ours, reference(timesteps).double(), atol=1e-12, rtol=0)


def test_alpha_bar_index_convention():
    schedule = NoiseSchedule.named("linear", 100)
    assert float(alpha_bar_at(schedule, -1)) == 1.0
    assert float(alpha_bar_at(schedule, 0)) == pytest.approx(1 - float(schedule.betas[0]))
    assert float(alpha_bar_at(schedule, 99)) == pytest.approx(float(torch.prod(1 - schedule.betas)))


def test_prediction_conversions_are_inverse():
    torch.manual_seed(0)
    x0, eps = torch.randn(3, 3, 4, 5), torch.randn(3, 3, 4, 5)
    a = torch.tensor([0.9, 0.5, 0.01], dtype=torch.float64)
    x_t = a.sqrt().float().view(-1, 1, 1, 1) * x0 + (1 - a).sqrt().float().view(-1, 1, 1, 1) * eps
    torch.testing.assert_close(x0_from_eps(x_t, eps, a), x0, atol=1e-4, rtol=0)
    torch.testing.assert_close(eps_from_x0(x_t, x0, a), eps, atol=1e-4, rtol=0)
    v = v_from_eps_x0(eps, x0, a)
    torch.testing.assert_close(x0_from_v(x_t, v, a), x0, atol=1e-5, rtol=0)


def test_explicit_betas_and_bad_schedules():
    schedule = NoiseSchedule([0.1, 0.2, 0.3])
    assert schedule.timesteps == 3
    assert schedule.to_config() == {"kind": "betas", "betas": pytest.approx([0.1, 0.2, 0.3])}
    assert NoiseSchedule.from_config(schedule.to_config()).timesteps == 3
    with pytest.raises(AnomsynthError, match="strictly between 0 and 1"):
        NoiseSchedule([0.1, 1.5])
    with pytest.raises(AnomsynthError, match="unknown noise schedule"):
        make_betas("quadratic", 10)
