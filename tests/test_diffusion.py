"""Residual diffusion: the schedule against an independent DDIM, the denoiser, guidance."""

import numpy as np
import pytest
import torch

from dcmotion.diffusion import DenoiserConfig, NoiseScheduleConfig, ResidualDenoiser, ddim_sample
from dcmotion.diffusion.denoiser import timestep_embedding
from dcmotion.diffusion.schedule import (
    add_noise,
    predicted_x0,
    regression_target,
    sampling_scheduler,
    train_scheduler,
)


def _betas(config: NoiseScheduleConfig) -> np.ndarray:
    """Independent of diffusers: DDPM's linear betas, or Stable Diffusion / MLD's
    "scaled_linear" (linear in sqrt(beta))."""
    t = config.num_train_timesteps
    if config.beta_schedule == "linear":
        return np.linspace(config.beta_start, config.beta_end, t, dtype=np.float64)
    return np.linspace(config.beta_start**0.5, config.beta_end**0.5, t, dtype=np.float64) ** 2


def _reference_ddim(eps_fn, x, config: NoiseScheduleConfig, steps: int) -> np.ndarray:
    """DDIM (Song et al. 2021, eq. 12 with sigma = 0) with "leading" spacing, steps_offset 1 and
    set_alpha_to_one False (the last step lands on abar_0), written from the formulas."""
    abar = np.cumprod(1.0 - _betas(config))
    ratio = config.num_train_timesteps // steps
    timesteps = (np.arange(steps) * ratio)[::-1] + 1
    for t in timesteps:
        prev = t - ratio
        a_t, a_prev = abar[t], abar[prev] if prev >= 0 else abar[0]
        eps = eps_fn(x, t)
        x0 = (x - np.sqrt(1 - a_t) * eps) / np.sqrt(a_t)
        x = np.sqrt(a_prev) * x0 + np.sqrt(1 - a_prev) * eps
    return x


@pytest.mark.parametrize("schedule", ["linear", "scaled_linear"])
@pytest.mark.parametrize("steps", [50, 7])
def test_ddim_loop_matches_independent_reference(schedule, steps):
    config = NoiseScheduleConfig(beta_schedule=schedule)

    def dummy(x, t):  # deterministic, depends on x and t
        return 0.3 * x + 0.001 * t

    noise = torch.randn(3, 4, 5, generator=torch.Generator().manual_seed(0))
    ours = ddim_sample(
        lambda x, t: dummy(x, t[:, None, None].float()),
        tuple(noise.shape),
        config,
        steps=steps,
        noise=noise,
    )
    ref = _reference_ddim(dummy, noise.double().numpy(), config, steps)
    np.testing.assert_allclose(ours.numpy(), ref, rtol=1e-4, atol=1e-4)


def test_schedulers_have_the_papers_settings():
    config = NoiseScheduleConfig()
    train = train_scheduler(config)
    np.testing.assert_allclose(train.betas.double().numpy(), _betas(config), rtol=1e-6)
    assert train.config.num_train_timesteps == 1000
    sampler = sampling_scheduler(config)
    sampler.set_timesteps(50)
    # MLD's 50 DDIM steps (model-facts.md B.3): 981, 961, ..., 21, 1
    assert sampler.timesteps.tolist() == list(range(981, 0, -20))


@pytest.mark.parametrize("prediction", ["epsilon", "sample", "v_prediction"])
@pytest.mark.parametrize("spacing", ["leading", "trailing"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_our_ddim_sampler_is_diffusers_ddim_bit_for_bit(prediction, spacing, dtype):
    """`DDIMSampler` against diffusers' DDIMScheduler with MLD's settings: the same timesteps,
    alpha-bars and samples, bit for bit, for every parameterisation, spacing, step count, eta
    and dtype (a network that is a fixed nonlinear function of x_t and t)."""
    from diffusers import DDIMScheduler

    from dcmotion.diffusion.schedule import DDIMSampler

    for schedule in ("linear", "scaled_linear"):
        config = NoiseScheduleConfig(
            beta_schedule=schedule, prediction=prediction, timestep_spacing=spacing
        )
        theirs = DDIMScheduler(
            num_train_timesteps=config.num_train_timesteps,
            beta_start=config.beta_start,
            beta_end=config.beta_end,
            beta_schedule=config.beta_schedule,
            clip_sample=False,
            set_alpha_to_one=False,
            steps_offset=1,
            prediction_type=config.prediction,
            timestep_spacing=config.timestep_spacing,
        )
        ours = DDIMSampler(config)
        assert torch.equal(ours.alphas_cumprod, theirs.alphas_cumprod)
        for steps in (1, 2, 4, 10, 50):
            for eta in (0.0, 0.5):
                theirs.set_timesteps(steps)
                ours.set_timesteps(steps)
                assert ours.timesteps.tolist() == theirs.timesteps.tolist()
                gen = torch.Generator().manual_seed(steps)
                x_ours = torch.randn(3, 4, 5, generator=gen).to(dtype)
                x_theirs = x_ours.clone()
                for t in ours.timesteps.tolist():
                    noise = torch.randn(3, 4, 5, generator=gen).to(dtype)
                    out = torch.tanh(x_ours * 0.7 + t / 500)  # the same "network" for both
                    x_ours = ours.step(out, t, x_ours, eta=eta, noise=noise)
                    out = torch.tanh(x_theirs * 0.7 + t / 500)
                    x_theirs = theirs.step(
                        out, t, x_theirs, eta=eta, variance_noise=noise
                    ).prev_sample
                    assert x_ours.dtype == x_theirs.dtype == dtype
                    assert torch.equal(x_ours, x_theirs), (schedule, steps, eta, t)


def test_sampling_does_not_import_diffusers():
    """Generating draws the residual with our DDIM sampler: diffusers' import (a scan of every
    installed package's metadata) is not paid by the first sentence."""
    import subprocess
    import sys

    code = (
        "import sys, torch\n"
        "from dcmotion.diffusion.schedule import NoiseScheduleConfig, ddim_sample\n"
        "ddim_sample(lambda x, t: x, (1, 2, 3), NoiseScheduleConfig(), steps=4)\n"
        "print('diffusers' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_add_noise_is_the_closed_form_forward_process():
    config = NoiseScheduleConfig(beta_schedule="scaled_linear")
    scheduler = train_scheduler(config)
    abar = np.cumprod(1.0 - _betas(config))
    x0, noise = torch.randn(4, 3, 2), torch.randn(4, 3, 2)
    t = torch.tensor([0, 10, 500, 999])
    got = add_noise(scheduler, x0, noise, t).numpy()
    a = abar[t.numpy()][:, None, None]
    np.testing.assert_allclose(
        got, np.sqrt(a) * x0.numpy() + np.sqrt(1 - a) * noise.numpy(), rtol=1e-5, atol=1e-6
    )


def test_same_seed_same_sample_and_start_noise_from_the_generator():
    config = NoiseScheduleConfig()

    def eps_fn(x, t):
        return 0.5 * x

    a = ddim_sample(eps_fn, (2, 3, 4), config, steps=5, generator=torch.Generator().manual_seed(7))
    b = ddim_sample(eps_fn, (2, 3, 4), config, steps=5, generator=torch.Generator().manual_seed(7))
    c = ddim_sample(eps_fn, (2, 3, 4), config, steps=5, generator=torch.Generator().manual_seed(8))
    assert torch.equal(a, b) and not torch.equal(a, c)


@pytest.mark.parametrize("bad", [0, 1001, 2.5])
def test_ddim_steps_out_of_range_are_refused(bad):
    with pytest.raises(ValueError, match="diffusion steps"):
        ddim_sample(lambda x, t: x, (1, 2, 3), NoiseScheduleConfig(), steps=bad)


def test_schedule_config_validation():
    with pytest.raises(ValueError, match="beta_start"):
        NoiseScheduleConfig(beta_start=0.1, beta_end=0.01).validate()
    with pytest.raises(ValueError, match="beta_schedule"):
        NoiseScheduleConfig(beta_schedule="cosine").validate()


def test_regression_targets_are_the_closed_forms():
    gen = torch.Generator().manual_seed(0)  # fixed values: the tolerance below is for these
    x0, noise = torch.randn(4, 3, 2, generator=gen), torch.randn(4, 3, 2, generator=gen)
    t = torch.tensor([0, 10, 500, 999])
    abar = np.cumprod(1.0 - _betas(NoiseScheduleConfig()))[t.numpy()][:, None, None]
    for kind, want in (
        ("epsilon", noise.numpy()),
        ("sample", x0.numpy()),
        ("v_prediction", np.sqrt(abar) * noise.numpy() - np.sqrt(1 - abar) * x0.numpy()),
    ):
        scheduler = train_scheduler(NoiseScheduleConfig(prediction=kind))
        got = regression_target(scheduler, x0, noise, t).numpy()
        # diffusers computes in float32 (sqrt of float32 alpha-bars): 1e-6 of unit values
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=2e-6)
    with pytest.raises(ValueError, match="prediction"):
        NoiseScheduleConfig(prediction="x0").validate()


def test_an_oracle_in_every_parameterisation_samples_the_same_point():
    """A network that knows x_0 outputs its noise, x_0 or v at every step; DDIM then lands on
    x_0 (up to the last step's sqrt(1 - abar_0) of noise) whichever it outputs."""
    x0 = torch.randn(2, 3, 4, generator=torch.Generator().manual_seed(1))
    start = torch.randn(2, 3, 4, generator=torch.Generator().manual_seed(2))
    abar = torch.from_numpy(np.cumprod(1.0 - _betas(NoiseScheduleConfig()))).float()
    samples = {}
    for kind in ("epsilon", "sample", "v_prediction"):

        def oracle(x_t, t, kind=kind):
            a = abar[t][:, None, None]
            eps = (x_t - a.sqrt() * x0) / (1 - a).sqrt()
            return {
                "epsilon": eps,
                "sample": x0,
                "v_prediction": a.sqrt() * eps - (1 - a).sqrt() * x0,
            }[kind]

        samples[kind] = ddim_sample(
            oracle, tuple(x0.shape), NoiseScheduleConfig(prediction=kind), steps=10, noise=start
        )
    for kind in ("sample", "v_prediction"):
        np.testing.assert_allclose(samples[kind].numpy(), samples["epsilon"].numpy(), atol=1e-4)
    assert (samples["sample"] - x0).abs().max() < 0.15


def test_trailing_spacing_starts_at_the_last_timestep():
    """Trailing spacing (Lin et al. 2024) puts the first of S steps at T - 1 where leading
    (MLD's) puts 1 step at t = 1; both end near 0 for many steps."""
    want = {
        ("leading", 1): [1],
        ("leading", 2): [501, 1],
        ("trailing", 1): [999],
        ("trailing", 2): [999, 499],
        ("trailing", 4): [999, 749, 499, 249],
    }
    for (spacing, steps), timesteps in want.items():
        scheduler = sampling_scheduler(NoiseScheduleConfig(timestep_spacing=spacing))
        scheduler.set_timesteps(steps)
        assert scheduler.timesteps.tolist() == timesteps
    with pytest.raises(ValueError, match="timestep_spacing"):
        NoiseScheduleConfig(timestep_spacing="linspace").validate()


def test_predicted_x0_inverts_every_parameterisation():
    x0, noise = torch.randn(4, 3, 2), torch.randn(4, 3, 2)
    t = torch.tensor([0, 10, 500, 999])
    for kind in ("epsilon", "sample", "v_prediction"):
        scheduler = train_scheduler(NoiseScheduleConfig(prediction=kind))
        x_t = add_noise(scheduler, x0, noise, t)
        out = regression_target(scheduler, x0, noise, t)
        np.testing.assert_allclose(predicted_x0(scheduler, out, x_t, t), x0, atol=2e-3)


@pytest.mark.parametrize("steps", [1, 2, 4])
def test_student_inputs_are_where_a_perfect_student_stands(steps):
    """A student whose x_0 estimate is the teacher's sample at every step meets, at DDIM step i,
    exactly the x_i `student_inputs` trains it on, and lands on the sample."""
    from dcmotion.diffusion.stage import student_inputs

    config = NoiseScheduleConfig(prediction="sample", timestep_spacing="trailing")
    x0 = torch.randn(3, 4, 5, generator=torch.Generator().manual_seed(3))
    start = torch.randn(3, 4, 5, generator=torch.Generator().manual_seed(4))
    seen = []

    def perfect(x_t, t):
        seen.append((x_t.clone(), t.clone()))
        return x0

    final = ddim_sample(perfect, tuple(x0.shape), config, steps=steps, noise=start)
    scheduler = sampling_scheduler(config)
    scheduler.set_timesteps(steps)
    for i, (x_t, t) in enumerate(seen):
        want, t_want = student_inputs(scheduler, start, x0, torch.full((3,), i))
        assert t.tolist() == t_want.tolist()
        np.testing.assert_allclose(want.numpy(), x_t.numpy(), atol=1e-5)
    np.testing.assert_allclose(seen[0][0].numpy(), start.numpy(), atol=1e-6)
    # the last step lands on x_0 but for sqrt(1 - abar_0) of the first step's noise direction
    assert (final - x0).abs().max() < 0.2


# --- the denoiser ---------------------------------------------------------------------------------
def _config(**kw) -> DenoiserConfig:
    base = dict(
        latent_dim=8,
        num_tokens=4,
        feature_dim=263,
        max_frames=40,
        cond_dim=6,
        d_model=16,
        num_layers=3,
        num_heads=2,
        ff_size=32,
        dropout=0.0,
        time_dim=16,
    )
    base.update(kw)
    return DenoiserConfig(**base)


def _inputs(config, batch=3, frames=24):
    g = torch.Generator().manual_seed(0)
    length = frames if config.target == "motion" else config.num_tokens
    x = torch.randn(batch, length, config.in_dim, generator=g)
    t = torch.tensor([1, 500, 999])[:batch]
    cond = torch.randn(batch, config.cond_dim, generator=g)
    structure = torch.randn(batch, config.num_tokens, config.latent_dim, generator=g)
    units = torch.tensor([6, 5, 6])[:batch]
    mask = torch.arange(frames)[None] < torch.tensor([24, 20, 24])[:batch, None]
    return x, t, cond, structure, units, mask if config.target == "motion" else None


def test_timestep_embedding_puts_cos_first():
    emb = timestep_embedding(torch.tensor([0, 3]), 8)
    assert emb.shape == (2, 8)
    np.testing.assert_allclose(emb[0].numpy(), [1, 1, 1, 1, 0, 0, 0, 0])
    assert abs(float(emb[1, 0]) - np.cos(3.0)) < 1e-6 and abs(float(emb[1, 4]) - np.sin(3.0)) < 1e-6


@pytest.mark.parametrize("target", ["residual", "latent", "motion"])
@pytest.mark.parametrize("condition", ["both", "text", "structure"])
def test_denoiser_shapes_for_every_table_row(target, condition):
    config = _config(target=target, condition=condition)
    model = ResidualDenoiser(config).eval()
    x, t, cond, structure, units, mask = _inputs(config)
    out = model(x, t, cond, structure, units, mask)
    assert out.shape == x.shape and torch.isfinite(out).all()


def test_structure_and_text_actually_condition_the_output():
    model = ResidualDenoiser(_config()).eval()
    x, t, cond, structure, units, _ = _inputs(_config())
    base = model(x, t, cond, structure, units)
    assert not torch.allclose(base, model(x, t, cond, structure + 1.0, units))
    assert not torch.allclose(base, model(x, t, cond * 0, structure, units))
    text_only = ResidualDenoiser(_config(condition="text")).eval()
    ref = text_only(x, t, cond, structure, units)
    assert torch.equal(ref, text_only(x, t, cond, None, units))  # structure is not read


def test_padded_frames_do_not_change_the_valid_ones():
    config = _config(target="motion")
    model = ResidualDenoiser(config).eval()
    x, t, cond, structure, units, mask = _inputs(config)
    out = model(x, t, cond, structure, units, mask)
    x2 = x.clone()
    x2[1, 20:] = 100.0  # sample 1 has 20 valid frames
    out2 = model(x2, t, cond, structure, units, mask)
    torch.testing.assert_close(out[1, :20], out2[1, :20])


def test_guidance_one_is_the_conditional_model_and_s_is_the_cfg_formula():
    model = ResidualDenoiser(_config()).eval()
    x, t, cond, structure, units, _ = _inputs(_config())
    with torch.no_grad():
        conditional = model(x, t, cond, structure, units)
        unconditional = model(x, t, torch.zeros_like(cond), structure, units)
        torch.testing.assert_close(
            model.guided_eps(x, t, cond, structure, units, None, 1.0), conditional
        )
        torch.testing.assert_close(
            model.guided_eps(x, t, cond, structure, units, None, 3.0),
            unconditional + 3.0 * (conditional - unconditional),
            rtol=1e-5,
            atol=1e-5,
        )


def test_bad_inputs_are_named():
    model = ResidualDenoiser(_config())
    x, t, cond, structure, units, _ = _inputs(_config())
    with pytest.raises(ValueError, match="structure"):
        model(x, t, cond, None, units)
    with pytest.raises(ValueError, match="cond must be"):
        model(x, t, cond[:, :3], structure, units)
    with pytest.raises(ValueError, match="x_t must"):
        model(x[:, :3], t, cond, structure, units)
    with pytest.raises(ValueError, match="target"):
        _config(target="noise").validate()


# --- does the denoiser use its text? --------------------------------------------------------------
def test_text_sensitivity_is_zero_for_a_denoiser_blind_to_text_and_positive_otherwise():
    from dcmotion.diffusion.diagnostics import text_sensitivity

    torch.manual_seed(0)
    cond = torch.randn(4, 6)
    for target in ("residual", "motion"):
        model = ResidualDenoiser(_config(target=target)).eval()
        rows = text_sensitivity(model, cond, [900, 100], frames=24)
        assert [t for t, _, _ in rows] == [900, 100]
        assert all(null > 0 and other > 0 for _, null, other in rows)  # random weights use it
        with torch.no_grad():  # the text token's projection zeroed: the text cannot reach eps
            model.text_proj[1].weight.zero_()
            model.text_proj[1].bias.zero_()
        assert all(
            null == 0 and other == 0
            for _, null, other in text_sensitivity(model, cond, [900, 100], frames=24)
        )
    # one sentence repeated: "another sentence" is the same one
    same = ResidualDenoiser(_config()).eval()
    assert all(other == 0 for _, _, other in text_sensitivity(same, cond[:1].repeat(3, 1), [500]))
    with pytest.raises(ValueError, match="not conditioned on text"):
        text_sensitivity(ResidualDenoiser(_config(condition="structure")), cond, [500])
    with pytest.raises(ValueError, match="B >= 2"):
        text_sensitivity(same, cond[:1], [500])
