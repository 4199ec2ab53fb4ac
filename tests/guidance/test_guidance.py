"""Guidance: the MediaPipe-face condition image and score distillation through diffusers.

The diffusion models are tiny random diffusers / transformers models built here, saved to a
temporary directory in the layout of the real weights (base model with subfolders, a separate
VAE, the ControlNet in ``diffusion_sd15`` as fp16-variant files) and loaded through the same
``SDSGuidance.from_pretrained`` path as real weights.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from tiny_models import build_tiny_models, write_tiny_controlnet

from hew.guidance import (
    CONTOUR_GROUPS,
    VIEW_SUFFIXES,
    ConditionInputError,
    GuidanceInputError,
    GuidanceModels,
    GuidanceUnavailable,
    SDSConfig,
    SDSGuidance,
    draw_mediapipe_face,
    draw_mediapipe_face_labels,
    landmark_visibility_from_depth,
    palette,
    pupil_positions,
    sds,
    sds_weight,
    timestep_bounds,
    view_direction,
    view_prompt,
    weights,
)
from hew.guidance import condition as cond_mod

# --------------------------------------------------------------------------------------------
# The condition image


def brute_force_labels(landmarks, visible, height, width, thickness=2.0, pupil_size=4):
    """Reference drawer: every pixel against every connection in drawing order (numpy, float64),
    then the pupil squares."""
    lm = np.asarray(landmarks, dtype=np.float64)
    vis = np.asarray(visible, dtype=bool)
    labels = np.zeros((height, width), dtype=np.int64)
    yy, xx = np.mgrid[0:height, 0:width]
    cx, cy = xx + 0.5, yy + 0.5

    def shown(i):
        x, y = lm[i]
        return vis[i] and 0 <= x <= width and 0 <= y <= height

    def centre(i):
        x, y = lm[i]
        return min(np.floor(x), width - 1) + 0.5, min(np.floor(y), height - 1) + 0.5

    r2 = (thickness / 2) ** 2
    for g, (_, connections, _) in enumerate(CONTOUR_GROUPS):
        for i, j in connections:
            if not (shown(i) and shown(j)):
                continue
            (ax, ay), (bx, by) = centre(i), centre(j)
            dx, dy = bx - ax, by - ay
            u = ((cx - ax) * dx + (cy - ay) * dy) / max(dx * dx + dy * dy, 1e-12)
            u = np.clip(u, 0, 1)
            d2 = (cx - ax - u * dx) ** 2 + (cy - ay - u * dy) ** 2
            labels[d2 <= r2 + 1e-6] = g + 1
    if lm.shape[0] >= 478:
        pupils = [(lm[468], vis[468]), (lm[473], vis[473])]
    else:
        pupils = []
        for eye in (cond_mod.RIGHT_EYE, cond_mod.LEFT_EYE):
            ids = sorted({i for e in eye for i in e})
            pupils.append((lm[ids].mean(0), vis[ids].mean() >= 0.5))
    half = pupil_size // 2
    for k, (p, v) in enumerate(pupils):
        if not (v and 0 <= p[0] <= width and 0 <= p[1] <= height):
            continue
        x, y = int(np.floor(p[0])), int(np.floor(p[1]))
        labels[max(y - half, 0) : max(y + half, 0), max(x - half, 0) : max(x + half, 0)] = (
            len(CONTOUR_GROUPS) + 1 + k
        )
    return labels


def group_boxes_landmarks(rng, n, size):
    """Landmarks with each contour group inside its own box (so no group's lines reach
    another's landmarks), the rest anywhere; a few fall outside the image."""
    lm = rng.uniform(0, size, (n, 2))
    cells = 3
    cell = size / cells
    for g, (_, connections, _) in enumerate(CONTOUR_GROUPS):
        ids = sorted({i for e in connections for i in e})
        r, c = divmod(g, cells)
        lo = np.array([c * cell + 4, r * cell + 4])
        lm[ids] = lo + rng.uniform(0, cell - 8, (len(ids), 2))
    return lm


@pytest.mark.parametrize("num_landmarks", [468, 478])
def test_condition_matches_brute_force(device, rng, num_landmarks):
    size = 72
    batch = 3
    lms = np.stack([group_boxes_landmarks(rng, num_landmarks, size) for _ in range(batch)])
    lms[0, :20] = rng.uniform(-10, size + 10, (20, 2))  # some off the image
    visible = rng.uniform(size=(batch, num_landmarks)) > 0.2
    visible[1] = True
    landmarks = torch.tensor(lms, dtype=torch.float32, device=device)
    mask = torch.tensor(visible, device=device)
    for thickness in (2.0, 3.0, 1.0):
        labels = draw_mediapipe_face_labels(landmarks, mask, size, size, thickness=thickness)
        assert (
            labels.shape == (batch, size, size) and labels.device.type == torch.device(device).type
        )
        for b in range(batch):
            ref = brute_force_labels(lms[b], visible[b], size, size, thickness)
            np.testing.assert_array_equal(labels[b].cpu().numpy(), ref)


def test_condition_colours_at_landmark_pixels(device, rng):
    size = 96
    lm = group_boxes_landmarks(rng, 478, size)
    # the pupils in the two free cells of the 3 x 3 grid of group boxes
    lm[cond_mod.RIGHT_PUPIL] = (size / 6 + rng.uniform(-5, 5), 5 * size / 6)
    lm[cond_mod.LEFT_PUPIL] = (size / 2 + rng.uniform(-5, 5), 5 * size / 6)
    image = draw_mediapipe_face(torch.tensor(lm[None], device=device), None, size, size)
    assert image.shape == (1, size, size, 3) and image.dtype == torch.float32
    rgb = (image[0].cpu().numpy() * 255).round().astype(int)
    pupil_rows = {}
    for k, idx in enumerate((cond_mod.RIGHT_PUPIL, cond_mod.LEFT_PUPIL)):
        x, y = np.floor(lm[idx]).astype(int)
        expected = (cond_mod.RIGHT_PUPIL_RGB, cond_mod.LEFT_PUPIL_RGB)[k]
        assert (rgb[y - 2 : y + 2, x - 2 : x + 2] == expected).all()
        pupil_rows[k] = (x, y)
    checked = 0
    for _, connections, colour in CONTOUR_GROUPS:
        for i in sorted({i for e in connections for i in e}):
            x, y = np.floor(lm[i]).astype(int)
            if any(abs(x - px) <= 2 and abs(y - py) <= 2 for px, py in pupil_rows.values()):
                continue  # under a pupil square, drawn last
            assert tuple(rgb[y, x]) == colour, (i, tuple(rgb[y, x]), colour)
            checked += 1
    assert checked == sum(len({i for e in c for i in e}) for _, c, _ in CONTOUR_GROUPS)
    # only the palette's colours appear, and the background is black
    colours = {tuple(c) for c in rgb.reshape(-1, 3)}
    assert colours <= {tuple(c) for c in palette().tolist()}
    assert (0, 0, 0) in colours


def test_condition_hidden_landmarks_are_left_out(device, rng):
    size = 64
    lm = torch.tensor(group_boxes_landmarks(rng, 468, size)[None], device=device)
    none_visible = torch.zeros(1, 468, dtype=torch.bool, device=device)
    assert draw_mediapipe_face(lm, none_visible, size, size).abs().max() == 0
    # hide the face oval: its colour disappears, the others stay
    visible = torch.ones(1, 468, dtype=torch.bool, device=device)
    oval = sorted({i for e in cond_mod.FACE_OVAL for i in e})
    visible[0, oval] = False
    labels = draw_mediapipe_face_labels(lm, visible, size, size)
    present = set(torch.unique(labels).tolist())
    assert 1 not in present and {2, 3, 4, 5, 6} <= present


def test_pupils_from_eye_contours(rng):
    lm = torch.tensor(rng.uniform(0, 50, (2, 468, 2)), dtype=torch.float32)
    vis = torch.ones(2, 468, dtype=torch.bool)
    right_ids = sorted({i for e in cond_mod.RIGHT_EYE for i in e})
    vis[1, right_ids[: len(right_ids) // 2 + 1]] = False  # most of the right eye hidden
    pos, shown = pupil_positions(lm, vis)
    torch.testing.assert_close(pos[:, 0], lm[:, right_ids].mean(1))
    assert shown.tolist() == [[True, True], [False, True]]


def test_condition_rejects_bad_input():
    with pytest.raises(ConditionInputError, match="468"):
        draw_mediapipe_face(torch.zeros(1, 100, 2), None)
    with pytest.raises(ConditionInputError, match=r"\[B, N, 2\]"):
        draw_mediapipe_face(torch.zeros(468, 2), None)
    with pytest.raises(ConditionInputError, match="visible"):
        draw_mediapipe_face(torch.zeros(2, 468, 2), torch.ones(1, 468, dtype=torch.bool))


def test_landmark_visibility_from_depth(device, rng):
    batch, height, width, n = 2, 16, 20, 50
    buffer = torch.tensor(rng.uniform(1, 2, (batch, height, width)), device=device)
    buffer[:, :, :3] = float("inf")  # background
    px = torch.tensor(rng.uniform(-2, width + 2, (batch, n, 2)), device=device)
    px[..., 1] = px[..., 1] * height / width
    col = px[..., 0].floor().clamp(0, width - 1).long()
    row = px[..., 1].floor().clamp(0, height - 1).long()
    surface = buffer[torch.arange(batch, device=device)[:, None], row, col]
    in_front = torch.tensor(rng.uniform(size=(batch, n)) > 0.5, device=device)
    depth = torch.where(in_front, surface - 0.001, surface + 0.5)
    depth = torch.where(torch.isinf(depth), torch.full_like(depth, 1.5), depth)
    visible = landmark_visibility_from_depth(px, depth, buffer, tolerance=0.01)
    inside = (px[..., 0] >= 0) & (px[..., 0] <= width) & (px[..., 1] >= 0) & (px[..., 1] <= height)
    expected = inside & (in_front | torch.isinf(surface))
    assert torch.equal(visible, expected)


# --------------------------------------------------------------------------------------------
# Schedules, weights and view prompts


def test_view_direction_and_prompts():
    az = torch.tensor([0.0, 44.0, -44.0, 46.0, 90.0, -134.0, 136.0, 180.0, -180.0, 360.0, 0.0])
    el = torch.tensor([0.0, 10.0, -10.0, 0.0, 30.0, 0.0, 0.0, 0.0, 0.0, 0.0, 61.0])
    names = [VIEW_SUFFIXES[v] for v in view_direction(az, el).tolist()]
    assert names == [
        "front view", "front view", "front view", "side view", "side view", "side view",
        "back view", "back view", "back view", "front view", "overhead view",
    ]  # fmt: skip
    assert view_prompt("a goblin", 2) == "a goblin, back view"


def test_timestep_bounds_anneal():
    cfg = SDSConfig(min_step_percent=0.02, max_step_percent=0.98, anneal="linear")
    assert timestep_bounds(cfg, 0, 100) == (0.02, 0.98)
    assert timestep_bounds(cfg, 100, 100) == pytest.approx((0.02, 0.5))
    assert timestep_bounds(cfg, 50, 100)[1] == pytest.approx(0.74)
    cfg.anneal = "sqrt"
    assert timestep_bounds(cfg, 25, 100)[1] == pytest.approx(0.98 - 0.48 * 0.5)
    cfg.anneal = "none"
    assert timestep_bounds(cfg, 100, 100) == (0.02, 0.98)
    with pytest.raises(GuidanceInputError):
        timestep_bounds(cfg, 101, 100)
    with pytest.raises(GuidanceInputError, match="anneal"):
        SDSConfig(anneal="cosine").validate()
    with pytest.raises(GuidanceInputError, match="min_step_percent"):
        SDSConfig(min_step_percent=0.9, max_step_percent=0.1).validate()


def test_sds_weights():
    ab = torch.tensor([0.1, 0.5, 0.9])
    torch.testing.assert_close(sds_weight(ab, "sds"), 1 - ab)
    torch.testing.assert_close(sds_weight(ab, "sqrt_alpha"), ab.sqrt() * (1 - ab))
    torch.testing.assert_close(sds_weight(ab, "uniform"), torch.ones(3))


# --------------------------------------------------------------------------------------------
# Tiny diffusers models on disk


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    """Paths of tiny random SD-like models laid out like the real ones."""
    return build_tiny_models(tmp_path_factory.mktemp("tiny_sd"))


def tiny_guidance(tiny_models, device, **config) -> SDSGuidance:
    """The guidance on the tiny models; uncompiled unless a test asks (on CUDA the product
    default compiles, which the compile tests cover: compiling in every test costs minutes)."""
    models = GuidanceModels(
        base=tiny_models["base"], vae=tiny_models["vae"], controlnet=tiny_models["controlnet"]
    )
    config = {"compile": False, "compile_vae": False, "channels_last": False, **config}
    return SDSGuidance.from_pretrained(models, SDSConfig(**config), device=device)


def random_condition(rng, batch, size, device):
    lms = np.stack([group_boxes_landmarks(rng, 478, size) for _ in range(batch)])
    return draw_mediapipe_face(torch.tensor(lms, device=device), None, size, size)


def reference_sds_image_grad(g: SDSGuidance, images, condition, prompt, negative, az, el, t, noise):
    """SDS written out from the definitions, with the networks called directly: returns the
    gradient w.r.t. images of sum(z * sg(w (eps_hat - eps))) / B and the latent gradient."""
    batch = images.shape[0]
    texts = [view_prompt(prompt, v) for v in view_direction(az, el).tolist()]
    tok = g.tokenizer(texts + [negative] * batch, padding="max_length", max_length=77,
                      truncation=True, return_tensors="pt")  # fmt: skip
    with torch.no_grad():
        emb = g.text_encoder(tok.input_ids.to(g.device))[0]
    x = images.detach().clone().requires_grad_(True)
    size = g.resolution
    xr = torch.nn.functional.interpolate(x.permute(0, 3, 1, 2), (size, size), mode="bilinear")
    z = (
        g.vae.encode((2 * xr - 1).to(g.dtype)).latent_dist.mean.float()
        * g.vae.config.scaling_factor
    )
    ab = g.scheduler.alphas_cumprod.to(g.device)[t].float().view(-1, 1, 1, 1)
    zt = (ab.sqrt() * z + (1 - ab).sqrt() * noise).detach()
    c = torch.nn.functional.interpolate(condition.permute(0, 3, 1, 2), (size, size), mode="nearest")
    with torch.no_grad():
        zin = torch.cat([zt, zt]).to(g.dtype)
        tin = torch.cat([t, t])
        cond_in = torch.cat([emb[:batch], emb[batch:]])
        cc = torch.cat([c, c]).to(g.dtype)
        down, mid = g.controlnet(zin, tin, encoder_hidden_states=cond_in, controlnet_cond=cc,
                                 return_dict=False)  # fmt: skip
        eps = g.unet(zin, tin, encoder_hidden_states=cond_in, down_block_additional_residuals=down,
                     mid_block_additional_residual=mid).sample.float()  # fmt: skip
    eps_c, eps_u = eps[:batch], eps[batch:]
    eps_hat = eps_u + g.config.guidance_scale * (eps_c - eps_u)
    grad = (1 - ab) * (eps_hat - noise)
    (z * grad).sum().div(batch).backward()
    return x.grad, grad / batch


def test_sds_step_matches_reference(tiny_models, device, rng):
    g = tiny_guidance(tiny_models, device, guidance_scale=7.5, sample_posterior=False)
    assert g.resolution == 32 and g.controlnet is not None
    assert g.dtype == (torch.float16 if torch.device(device).type == "cuda" else torch.float32)
    prompt, negative = "a goblin", "blurry"
    g.set_prompt(prompt, negative)
    batch = 3
    images = torch.tensor(rng.uniform(size=(batch, 48, 48, 3)), dtype=torch.float32, device=device)
    images.requires_grad_(True)
    condition = random_condition(rng, batch, 32, device)
    az = torch.tensor([10.0, 170.0, 80.0])
    el = torch.tensor([0.0, 5.0, 20.0])
    t = torch.tensor([50, 500, 950], device=device)
    noise = torch.tensor(
        rng.standard_normal((batch, 4, 16, 16)), dtype=torch.float32, device=device
    )
    loss, info = g(images, condition, az, el, step=3, total_steps=10, timesteps=t, noise=noise)
    loss.backward()
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert torch.isfinite(images.grad).all() and images.grad.abs().max() > 0
    assert info["views"].tolist() == [0, 2, 1] and info["timesteps"].tolist() == [50, 500, 950]
    ref_grad, ref_latent_grad = reference_sds_image_grad(
        g, images, condition, prompt, negative, az, el, t, noise
    )
    tol = 1e-4 if g.dtype == torch.float32 else 2e-2
    scale = ref_grad.abs().max()
    torch.testing.assert_close(images.grad / scale, ref_grad / scale, atol=tol, rtol=tol)
    # the surrogate loss is 0.5 ||grad||^2 / B of the latent gradient
    latent_grad = ref_latent_grad * batch
    torch.testing.assert_close(
        loss, 0.5 * latent_grad.pow(2).sum() / batch, rtol=10 * tol, atol=0.0
    )
    # zero-mean-ish: the mean of the latent gradient is small against its spread
    rms = info["grad_norm"] / latent_grad.numel() ** 0.5
    assert abs(float(info["grad_mean"])) < 0.25 * float(rms)


def test_sds_random_draws_annealing_and_prompt_cache(tiny_models, device, rng):
    g = tiny_guidance(tiny_models, device, anneal="linear", anneal_end_max_percent=0.3, seed=7)
    calls = []
    g.text_encoder.register_forward_hook(lambda *args: calls.append(1))
    g.set_prompt("an old wizard")
    assert len(calls) == 2  # the four view prompts in one batch, the negative prompt in another
    images = torch.rand(2, 32, 32, 3, device=device, requires_grad=True)
    condition = random_condition(rng, 2, 32, device)
    seen = []
    for step in (0, 10, 20):
        loss, info = g(images, condition, torch.tensor([0.0, 90.0]), torch.zeros(2), step, 20)
        loss.backward()
        seen.append(info["timesteps"])
        assert torch.isfinite(images.grad).all()
    assert len(calls) == 2  # embeddings were computed once
    high_at_end = round(0.3 * 999)
    assert (seen[-1] <= high_at_end).all() and (seen[-1] >= round(0.02 * 999)).all()
    # the same seed gives the same draws
    g2 = tiny_guidance(tiny_models, device, anneal="linear", anneal_end_max_percent=0.3, seed=7)
    g2.set_prompt("an old wizard")
    _, info2 = g2(images, condition, torch.tensor([0.0, 90.0]), torch.zeros(2), 0, 20)
    assert torch.equal(info2["timesteps"], seen[0])


def test_sds_condition_drives_controlnet_and_none_skips_it(tiny_models, device, rng):
    g = tiny_guidance(tiny_models, device, sample_posterior=False)
    g.set_prompt("a face")
    images = torch.rand(1, 32, 32, 3, device=device)
    t = torch.tensor([400], device=device)
    noise = torch.randn(1, 4, 16, 16, device=device)
    args = (torch.zeros(1), torch.zeros(1), 0, 1)
    grads = []
    for c in (random_condition(rng, 1, 32, device), random_condition(rng, 1, 32, device), None):
        x = images.clone().requires_grad_(True)
        loss, _ = g(x, c, *args, timesteps=t, noise=noise)
        loss.backward()
        grads.append(x.grad)
    assert not torch.allclose(grads[0], grads[1])
    assert not torch.allclose(grads[0], grads[2]) and torch.isfinite(grads[2]).all()


def test_sds_nan_to_num_and_clipping(tiny_models, device, rng):
    g = tiny_guidance(tiny_models, device, grad_clip=0.05)
    g.set_prompt("a goblin")
    unet = g._unet_forward

    def poisoned(*args, **kwargs):
        out = unet(*args, **kwargs)
        sample = out[0].clone()
        sample[..., :3, :] = float("nan")
        sample[..., 3:5, :] = float("inf")
        return (sample,)

    g._unet_forward = poisoned
    images = torch.rand(2, 32, 32, 3, device=device, requires_grad=True)
    loss, info = g(
        images, random_condition(rng, 2, 32, device), torch.zeros(2), torch.zeros(2), 0, 1
    )
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(images.grad).all()
    assert int(info["nonfinite"]) == 2 * 4 * 5 * 16
    assert float(info["grad_abs_max"]) <= 0.05 + 1e-6

    def all_nan(*args, **kwargs):
        return (torch.full_like(unet(*args, **kwargs)[0], float("nan")),)

    g._unet_forward = all_nan
    images.grad = None
    loss, info = g(images, None, torch.zeros(2), torch.zeros(2), 0, 1)
    loss.backward()
    assert loss.item() == 0.0 and images.grad.abs().max() == 0


def test_sds_rejects_bad_input(tiny_models):
    g = tiny_guidance(tiny_models, "cpu")
    images = torch.rand(2, 32, 32, 3)
    with pytest.raises(GuidanceInputError, match="set_prompt"):
        g(images, None, torch.zeros(2), torch.zeros(2), 0, 1)
    g.set_prompt("a goblin")
    with pytest.raises(GuidanceInputError, match=r"\[B, H, W, 3\]"):
        g(images.permute(0, 3, 1, 2), None, torch.zeros(2), torch.zeros(2), 0, 1)
    with pytest.raises(GuidanceInputError, match="condition"):
        g(images, torch.rand(1, 32, 32, 3), torch.zeros(2), torch.zeros(2), 0, 1)
    with pytest.raises(GuidanceInputError, match="azimuth"):
        g(images, None, torch.zeros(3), torch.zeros(2), 0, 1)
    with pytest.raises(GuidanceInputError, match="step"):
        g(images, None, torch.zeros(2), torch.zeros(2), 5, 1)
    with pytest.raises(GuidanceInputError, match="prompt"):
        g.set_prompt("  ")


def test_local_copy_through_environment(tiny_models, monkeypatch):
    """The message's instructions work: HEW_* variables pointing at local directories (the
    ControlNet directory given either with or without its diffusion_sd15 subfolder)."""
    monkeypatch.setenv("HEW_SD_MODEL", tiny_models["base"])
    monkeypatch.setenv("HEW_SD_VAE", tiny_models["vae"])
    for controlnet in (tiny_models["controlnet"], tiny_models["controlnet"] + "/diffusion_sd15"):
        monkeypatch.setenv("HEW_CONTROLNET", controlnet)
        g = SDSGuidance.from_pretrained(device="cpu")
        assert g.controlnet is not None and g.resolution == 32
    monkeypatch.setenv("HEW_CONTROLNET", "none")
    assert SDSGuidance.from_pretrained(device="cpu").controlnet is None


@pytest.mark.parametrize("changes, words", [
    ({"cross_attention_dim": 48}, "cross_attention_dim 48 vs 32"),
    ({"block_out_channels": (32, 96)}, "block_out_channels (32, 96) vs (32, 64)"),
    ({"layers_per_block": 2}, "layers_per_block 2 vs 1"),
])  # fmt: skip
def test_mismatched_controlnet_is_refused_at_load(tiny_models, tmp_path, changes, words):
    """A ControlNet of another base model family must be refused when it loads, naming both
    models, not at the first step with a bare shape error."""
    bad = write_tiny_controlnet(tmp_path / "other_controlnet", **changes)
    models = GuidanceModels(base=tiny_models["base"], vae=tiny_models["vae"], controlnet=bad)
    with pytest.raises(GuidanceUnavailable) as err:
        weights.load_components(models)
    message = str(err.value)
    assert words in message and bad in message and tiny_models["base"] in message, message
    assert "does not match the UNet" in message


def test_text_encoder_that_does_not_match_the_unet_is_refused(tiny_models, rng):
    """A base folder whose text encoder comes from another model (hidden size != the UNet's
    cross-attention width)."""
    parts = weights.load_components(GuidanceModels(
        base=tiny_models["base"], vae=tiny_models["vae"], controlnet=None))
    width = int(rng.integers(33, 64))
    parts["text_encoder"].config.hidden_size = width
    with pytest.raises(GuidanceUnavailable, match=rf"text encoder of .*\(hidden_size {width}\) "
                                                  r"does not match the UNet .*dim 32"):
        weights.check_components_match(parts, GuidanceModels(base=tiny_models["base"]))


def test_offline_message_names_models(monkeypatch, tmp_path):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    for name in ("HEW_SD_MODEL", "HEW_SD_VAE", "HEW_CONTROLNET"):
        monkeypatch.delenv(name, raising=False)
    start = time.perf_counter()
    with pytest.raises(GuidanceUnavailable) as err:
        SDSGuidance.from_pretrained(GuidanceModels(cache_dir=str(tmp_path)), device="cpu")
    assert time.perf_counter() - start < 30  # no network retries
    message = str(err.value)
    for needed in (
        "SG161222/Realistic_Vision_V5.1_noVAE", "stabilityai/sd-vae-ft-mse",
        "CrucibleAI/ControlNetMediaPipeFace", "diffusion_sd15", "HEW_SD_MODEL", "HEW_SD_VAE",
        "HEW_CONTROLNET", "local copy", "HEW_ALLOW_DOWNLOAD",
    ):  # fmt: skip
        assert needed in message, needed
    assert isinstance(err.value, RuntimeError)
    with pytest.raises(GuidanceUnavailable, match="no directory"):
        SDSGuidance.from_pretrained(GuidanceModels(base=str(tmp_path / "missing" / "rv51")))


def test_downloads_only_when_allowed(monkeypatch, tmp_path):
    """No network at run time unless HEW_ALLOW_DOWNLOAD=1; then an unreachable hub is reported
    at once (no retries) in the same message."""
    for name in ("HEW_SD_MODEL", "HEW_SD_VAE", "HEW_CONTROLNET", "HF_HUB_OFFLINE"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.delenv("HEW_ALLOW_DOWNLOAD", raising=False)
    assert GuidanceModels().local_files_only
    probes = []
    monkeypatch.setattr(weights, "_hub_reachable", lambda *a: probes.append(1) or False)
    with pytest.raises(GuidanceUnavailable):
        SDSGuidance.from_pretrained(GuidanceModels(cache_dir=str(tmp_path)), device="cpu")
    assert probes == []  # never asked the network
    monkeypatch.setenv("HEW_ALLOW_DOWNLOAD", "1")
    assert not GuidanceModels().local_files_only
    with pytest.raises(GuidanceUnavailable, match="hub: not reachable"):
        SDSGuidance.from_pretrained(GuidanceModels(cache_dir=str(tmp_path)), device="cpu")
    assert probes == [1]


def test_text_embeddings_per_view_and_without_view_prompts(tiny_models):
    g = tiny_guidance(tiny_models, "cpu")
    views = torch.arange(4.0)[:, None, None].expand(4, 77, 32).clone()
    g.set_text_embeddings(views, torch.full((77, 32), -1.0))
    az, el = torch.tensor([0.0, 90.0, 180.0, 0.0]), torch.tensor([0.0, 0.0, 0.0, 80.0])
    picked = g.text_embeddings(az, el)[:, 0, 0]
    assert picked.tolist() == [0.0, 1.0, 2.0, 3.0]
    with pytest.raises(GuidanceInputError, match="negative"):
        g.set_text_embeddings(views, torch.zeros(1, 10, 32))
    plain = tiny_guidance(tiny_models, "cpu", view_prompts=False)
    plain.set_prompt("a goblin")
    assert plain.text_embeddings(az, el).shape == (4, 77, 32)
    assert set(plain._embedding_cache) == {"a goblin", sds.DEFAULT_NEGATIVE_PROMPT}
    g.set_prompt("a goblin")
    assert {view_prompt("a goblin", v) for v in range(4)} <= set(g._embedding_cache)
    torch.testing.assert_close(g.text_embeddings(az[:1], el[:1])[0], g.encode_text(
        [view_prompt("a goblin", 0)])[0])  # fmt: skip


def test_vae_math_attention_matches_sdpa(tiny_models, device, rng):
    """The VAE's attention as plain matmuls (the default, see SDSConfig) gives SDPA's latents
    and image gradient."""
    from diffusers.models.attention_processor import AttnProcessor, AttnProcessor2_0

    g = tiny_guidance(tiny_models, device, sample_posterior=False)
    processors = list(g.vae.attn_processors.values())
    assert processors and all(isinstance(p, AttnProcessor) for p in processors)
    images = torch.tensor(rng.uniform(size=(2, 32, 32, 3)), dtype=torch.float32, device=device)
    probe = torch.tensor(rng.standard_normal((2, 4, 16, 16)), dtype=torch.float32, device=device)

    def encode_and_grad():
        x = images.clone().requires_grad_(True)
        z = g.encode_images(x)
        (z * probe).sum().backward()
        return z.detach(), x.grad

    z_math, grad_math = encode_and_grad()
    g.vae.set_attn_processor(AttnProcessor2_0())
    z_sdpa, grad_sdpa = encode_and_grad()
    tol = 1e-5 if g.dtype == torch.float32 else 1e-2
    torch.testing.assert_close(z_math, z_sdpa, atol=tol, rtol=tol)
    torch.testing.assert_close(grad_math, grad_sdpa, atol=tol * grad_sdpa.abs().max(), rtol=tol)


def test_encoder_moments_equal_diffusers_posterior(tiny_models, device, rng):
    """The posterior's mean and std as the guidance computes them (one traceable function for
    torch.compile) equal diffusers' ``vae.encode(x).latent_dist``, and channels_last input
    gives the same latents."""
    g = tiny_guidance(tiny_models, device, sample_posterior=False)
    x = torch.tensor(rng.uniform(-1, 1, size=(2, 3, 32, 32)), dtype=g.dtype, device=device)
    mean, std = g._encoder_moments(x)
    posterior = g.vae.encode(x).latent_dist
    torch.testing.assert_close(mean, posterior.mean)
    torch.testing.assert_close(std, posterior.std)
    assert float(std.std()) > 0  # a real spread, not a constant
    images = torch.tensor(rng.uniform(size=(2, 32, 32, 3)), dtype=torch.float32, device=device)
    z = g.encode_images(images)
    g.channels_last = True
    g.vae.to(memory_format=torch.channels_last)
    tol = 1e-5 if g.dtype == torch.float32 else 1e-2
    try:
        torch.testing.assert_close(g.encode_images(images), z, atol=tol, rtol=tol)
    finally:
        g.channels_last = False
        g.vae.to(memory_format=torch.contiguous_format)


@pytest.mark.parametrize("channels_last", [False, True], ids=["nchw", "channels_last"])
def test_compiled_vae_encoder_matches_eager(tiny_models, device, rng, channels_last):
    """compile_vae (torch.compile of the encoder's moments, forward and backward) gives the
    eager latents and image gradient; with channels_last too (the CUDA defaults), through the
    NHWC group norms that then replace the encoder's."""
    import warnings

    eager = tiny_guidance(tiny_models, device, sample_posterior=False, cuda_graphs=False)
    compiled = tiny_guidance(tiny_models, device, sample_posterior=False, compile_vae=True,
                             channels_last=channels_last)
    assert compiled.vae_group_norm_nhwc == channels_last
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no fallback to eager
        assert_same_encoding(eager, compiled, rng, device)
    assert compiled._encoder_forward.compiled is not None  # still compiled after the backward


def assert_same_encoding(reference: SDSGuidance, other: SDSGuidance, rng, device) -> None:
    """Both guidances encode random images to the same latents, with the same image gradient
    of a random probe of the latents."""
    images = torch.tensor(rng.uniform(size=(2, 32, 32, 3)), dtype=torch.float32, device=device)
    probe = torch.tensor(rng.standard_normal((2, 4, 16, 16)), dtype=torch.float32, device=device)
    out = []
    for g in (reference, other):
        x = images.clone().requires_grad_(True)
        z = g.encode_images(x)
        (z * probe).sum().backward()
        out.append((z.detach(), x.grad))
    tol = 1e-5 if reference.dtype == torch.float32 else 1e-2
    torch.testing.assert_close(out[1][0], out[0][0], atol=tol, rtol=tol)
    scale = out[0][1].abs().max()
    torch.testing.assert_close(out[1][1] / scale, out[0][1] / scale, atol=tol, rtol=tol)


@pytest.mark.parametrize("channels_last", [False, True])
def test_group_norm_nhwc_matches_group_norm(device, rng, channels_last):
    """group_norm_nhwc equals torch.nn.functional.group_norm, values and gradients, on
    contiguous and channels_last input, and keeps channels_last memory without a copy."""
    from hew.guidance.acceleration import GroupNormNHWC, group_norm_nhwc

    x = torch.tensor(rng.standard_normal((2, 12, 5, 7)), dtype=torch.float64, device=device)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    x.requires_grad_(True)
    w = torch.tensor(rng.standard_normal(12), device=device, requires_grad=True)
    b = torch.tensor(rng.standard_normal(12), device=device, requires_grad=True)
    probe = torch.tensor(rng.standard_normal((2, 12, 5, 7)), device=device)
    y = group_norm_nhwc(x, 4, w, b, 1e-5)
    ref = torch.nn.functional.group_norm(x, 4, w, b, 1e-5)
    torch.testing.assert_close(y, ref, rtol=1e-12, atol=1e-12)
    got = torch.autograd.grad((y * probe).sum(), (x, w, b))
    want = torch.autograd.grad((ref * probe).sum(), (x, w, b))
    for a, c in zip(got, want, strict=True):
        torch.testing.assert_close(a, c, rtol=1e-10, atol=1e-10)
    assert y.is_contiguous(memory_format=torch.channels_last) == channels_last
    norm = torch.nn.GroupNorm(4, 12).double().to(device)
    ref_module = torch.nn.functional.group_norm(x, 4, norm.weight, norm.bias, norm.eps)
    norm.__class__ = GroupNormNHWC
    torch.testing.assert_close(norm(x), ref_module, rtol=1e-12, atol=1e-12)


def test_vae_group_norm_nhwc_gives_the_same_latents(tiny_models, device, rng):
    """vae_group_norm_nhwc swaps the encoder's group norms and leaves latents and image
    gradients as they were."""
    from hew.guidance.acceleration import GroupNormNHWC

    plain = tiny_guidance(tiny_models, device, sample_posterior=False)
    nhwc = tiny_guidance(tiny_models, device, sample_posterior=False, vae_group_norm_nhwc=True)
    assert any(isinstance(m, GroupNormNHWC) for m in nhwc.vae.encoder.modules())
    assert not any(isinstance(m, GroupNormNHWC) for m in plain.vae.modules())
    assert_same_encoding(plain, nhwc, rng, device)


def test_speed_defaults_and_compile_fallback(tiny_models, device, rng, monkeypatch):
    """compile / compile_vae / channels_last default to on for CUDA with Triton and off on the
    CPU; a network whose compilation fails warns once and runs uncompiled, with the eager
    result."""
    from hew.guidance import acceleration
    from hew.guidance import sds as S

    cuda = torch.device(device).type == "cuda" and acceleration._triton_available()
    models = GuidanceModels(
        base=tiny_models["base"], vae=tiny_models["vae"], controlnet=tiny_models["controlnet"]
    )
    g = SDSGuidance.from_pretrained(models, SDSConfig(cuda_graphs=False), device=device)
    assert (g.use_compile, g.use_compile_vae, g.channels_last) == (cuda, cuda, cuda)
    assert g.vae_group_norm_nhwc == cuda  # follows channels_last + compile_vae
    nhwc = any(isinstance(m, acceleration.GroupNormNHWC) for m in g.vae.encoder.modules())
    assert nhwc == cuda
    g.vae.to(memory_format=torch.contiguous_format)

    def broken_compile(fn, *args, **kwargs):
        def fail(*a, **k):
            raise RuntimeError("no C compiler found\nsecond line")
        return fail

    monkeypatch.setattr(S.torch, "compile", broken_compile)
    eager = tiny_guidance(tiny_models, device, sample_posterior=False, cuda_graphs=False)
    broken = tiny_guidance(tiny_models, device, sample_posterior=False, cuda_graphs=False,
                           compile=True, compile_vae=True)
    assert isinstance(broken._encoder_forward, acceleration.CompiledOrEager)
    images = torch.tensor(rng.uniform(size=(1, 32, 32, 3)), dtype=torch.float32, device=device)
    with pytest.warns(RuntimeWarning, match="torch.compile of the VAE encoder failed.*no C "):
        z = broken.encode_images(images)
    torch.testing.assert_close(z, eager.encode_images(images))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once: the second call is quietly eager
        torch.testing.assert_close(broken.encode_images(images), z)

    class BackwardFails(torch.autograd.Function):
        @staticmethod
        def forward(ctx, x):
            return x.clone()

        @staticmethod
        def backward(ctx, g):
            raise RuntimeError("backward compile failed")

    def compile_with_broken_backward(fn, *args, **kwargs):
        def run(x):
            mean, std = fn(BackwardFails.apply(x))
            return mean, std
        return run

    # a compiled forward whose backward fails (AOTAutograd compiles it lazily): caught on the
    # first call, so the SDS step's own backward runs uncompiled
    monkeypatch.setattr(S.torch, "compile", compile_with_broken_backward)
    lazy = tiny_guidance(tiny_models, device, sample_posterior=False, cuda_graphs=False,
                         compile_vae=True)
    x = images.clone().requires_grad_(True)
    with pytest.warns(RuntimeWarning, match="VAE encoder failed.*backward compile failed"):
        z = lazy.encode_images(x)
    z.sum().backward()
    assert x.grad is not None and float(x.grad.abs().max()) > 0


def test_compile_fuses_projections_without_changing_the_noise_prediction(
    tiny_models, device, rng, monkeypatch
):
    """With compile the UNet's and ControlNet's q/k/v projections are fused (once); the noise
    prediction stays as unfused (torch.compile replaced by the identity, to test the fusion
    alone on any device)."""
    from hew.guidance import sds as S

    monkeypatch.setattr(S.torch, "compile", lambda fn, *a, **k: fn)
    plain = tiny_guidance(tiny_models, device, cuda_graphs=False)
    fused = tiny_guidance(tiny_models, device, cuda_graphs=False, compile=True)
    assert getattr(fused.unet, "original_attn_processors", None) is not None
    assert getattr(plain.unet, "original_attn_processors", None) is None
    emb = torch.tensor(rng.standard_normal((2, 77, 32)), dtype=torch.float32)
    neg = torch.tensor(rng.standard_normal((1, 77, 32)), dtype=torch.float32)
    for g in (plain, fused):
        g.set_text_embeddings(emb[:1], neg)
    latents = torch.tensor(rng.standard_normal((2, 4, 16, 16)), dtype=torch.float32,
                           device=device)
    t = torch.tensor([50, 600], device=device)
    cond = plain.prepare_condition(random_condition(rng, 2, 32, device))
    text = emb.to(device, plain.dtype)
    want = plain.predict_noise(latents, t, text, cond)
    got = fused.predict_noise(latents, t, text, cond)
    assert want.abs().max() > 0
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4 * float(want.abs().max()))


@pytest.mark.parametrize("compiled", [False, True], ids=["eager_graphs", "compiled_graphs"])
def test_cuda_graphs_match_eager(tiny_models, device, rng, compiled):
    """With cuda_graphs the noise prediction and the VAE encoder replay captured graphs (on
    CUDA; the CPU ignores the flag), of the compiled functions with compile / compile_vae:
    same loss and image gradient as eager, for two calls with different images (the replays
    read the new inputs)."""
    if compiled and torch.device(device).type != "cuda":
        pytest.skip("graphs of compiled functions need CUDA (compile alone: the test above)")
    eager = tiny_guidance(tiny_models, device, guidance_scale=7.5, cuda_graphs=False)
    graphs = tiny_guidance(tiny_models, device, guidance_scale=7.5, cuda_graphs=True,
                           compile=compiled, compile_vae=compiled)
    # the default: graphs on CUDA, compiled or not
    for options in ({}, {"compile_vae": True}):
        assert tiny_guidance(tiny_models, device, **options)._use_graphs() == (
            torch.device(device).type == "cuda")
    emb = torch.tensor(rng.standard_normal((1, 77, 32)), dtype=torch.float32)
    neg = torch.tensor(rng.standard_normal((1, 77, 32)), dtype=torch.float32)
    for g in (eager, graphs):
        g.set_text_embeddings(emb, neg)
    batch = 2
    condition = random_condition(rng, batch, 32, device)
    t = torch.tensor([100, 700], device=device)
    for _ in range(2):
        images = torch.tensor(rng.uniform(size=(batch, 32, 32, 3)), dtype=torch.float32,
                              device=device)
        noise = torch.tensor(rng.standard_normal((batch, 4, 16, 16)), dtype=torch.float32,
                             device=device)
        results = []
        for g in (eager, graphs):
            g.generator.manual_seed(5)  # the same posterior sample
            x = images.clone().requires_grad_(True)
            loss, _ = g(x, condition, torch.tensor([0.0, 90.0]), torch.zeros(2), step=1,
                        total_steps=10, timesteps=t, noise=noise)
            loss.backward()
            results.append((loss.detach(), x.grad))
        tol = 1e-5 if eager.dtype == torch.float32 else 2e-2
        torch.testing.assert_close(results[1][0], results[0][0], rtol=tol, atol=0.0)
        scale = results[0][1].abs().max()
        torch.testing.assert_close(results[1][1] / scale, results[0][1] / scale, atol=tol,
                                   rtol=tol)
    if torch.device(device).type == "cuda":
        assert {k[0] for k in graphs._graphs} == {"noise", "vae"}
    else:
        assert not graphs._graphs


def test_sds_config_fields_take_their_declared_types():
    from hew.guidance import GuidanceInputError, SDSConfig

    cfg = SDSConfig(guidance_scale="7.5e1", grad_clip="1e-2", resolution="64", compile="off")
    cfg.validate()
    assert (cfg.guidance_scale, cfg.grad_clip, cfg.resolution, cfg.compile) == \
        (75.0, 0.01, 64, False)
    with pytest.raises(GuidanceInputError, match=r"grad_clip is 'none\?' .*a number or null"):
        SDSConfig(grad_clip="none?").validate()


@pytest.mark.parametrize("field, value, words", [
    ("guidance_scale", -1.0, r"^guidance_scale must be a finite number >= 0, got -1\.0"),
    ("grad_clip", 0.0, r"^grad_clip must be a finite number > 0, got 0\.0"),
    ("weighting", "tada", r"^weighting must be one of sds, sqrt_alpha, uniform, got 'tada'"),
    ("dtype", "float8", r"^dtype must be one of float16, float32, bfloat16, got 'float8'"),
    ("resolution", 4, r"^resolution must be at least 8, got 4"),
])
def test_sds_config_checks_name_the_setting(field, value, words):
    """SDSConfig's fields are checked by hew.run.settings' one mechanism (metadata, then the
    rules between fields), as the components of hew fit and generate are."""
    from hew.guidance import GuidanceInputError, SDSConfig

    with pytest.raises(GuidanceInputError, match=words):
        SDSConfig(**{field: value}).validate()
