"""The detector's training scenes: the fine-tune's short-shutter scenes are the same courts, as grey,
with the ball frozen (training/dataset.py). Torch is not needed to render them."""

from __future__ import annotations

import numpy as np

from hw_mocks.presets import make_world
from training.dataset import SHORT_EXPOSURES_US, random_scene, render_clip, short_shutter_options


def test_short_shutter_preset_scene_is_as_grey_with_the_ball_frozen() -> None:
    seed = 512
    opts = short_shutter_options(seed)
    assert opts["exposure_us"] in SHORT_EXPOSURES_US and 0.0 <= opts["gain_db"] <= 12.0
    assert opts == short_shutter_options(seed)  # the scene is a function of its seed
    default, short = make_world("begira", seed), make_world("begira", seed, **opts)
    t_ns = default.bounces(0, int(6e9))[0].t_ns
    grey_default = float(np.median(default.render(t_ns)))
    grey_short = float(np.median(short.render(t_ns)))
    # The light was raised for the shorter exposure and the gain: the court keeps its grey level
    # (the preset's own light is drawn from the same range, not the same value).
    assert 0.7 < grey_short / grey_default < 1.4
    clip = render_clip(seed, n_frames=6, h264_share=0.0, preset="begira", world_options={**opts, "seen_s": 0.2})
    blur = [b for b, c in zip(clip.blur_px, clip.centers) if c is not None]
    assert blur and float(np.median(blur)) < 1.0  # frozen: under a pixel of travel
    assert clip.exposure_us == opts["exposure_us"]
    long = render_clip(seed, n_frames=6, h264_share=0.0, preset="begira", world_options={"seen_s": 0.2})
    long_blur = [b for b, c in zip(long.blur_px, long.centers) if c is not None]
    # Travel during the exposure scales with it: 4-20x less than at the preset's 2 ms.
    assert np.median(blur) < np.median(long_blur) * opts["exposure_us"] / 2000.0 * 1.01


def test_short_shutter_random_scene_keeps_the_scene_and_shortens_the_exposure() -> None:
    for seed in range(5):
        cfg, t_c = random_scene(seed)
        short, t_s = random_scene(seed, short_shutter=True)
        assert t_c == t_s
        assert np.allclose(cfg.camera.K, short.camera.K) and cfg.ball == short.ball
        assert short.exposure_us in SHORT_EXPOSURES_US and short.gain_db <= 12.0
        # the court's grey (lighting × albedo × exposure × gain) is drawn from the same range
        grey = short.lighting * short.court_albedo * short.exposure_us / 1000.0 * 10 ** (short.gain_db / 20)
        assert 45.0 <= grey <= 140.0


def test_dataset_cache_is_used_only_for_the_recipe_it_was_rendered_from(tmp_path, monkeypatch) -> None:
    import training.dataset as ds

    cache = str(tmp_path / "samples.npz")
    first = ds.build_dataset(1, cache=cache, n_frames=4)
    assert len(first["x"]) > 0
    calls = []
    real = ds.render_clip
    monkeypatch.setattr(ds, "render_clip", lambda *a, **k: calls.append(a) or real(*a, **k))
    again = ds.build_dataset(1, cache=cache, n_frames=4)
    assert calls == [] and set(again) == set(first)  # the same recipe: read back, nothing rendered
    assert all(np.array_equal(again[k], first[k]) for k in first)
    more = ds.build_dataset(1, cache=cache, n_frames=4, n_short=1)  # another recipe: rendered afresh
    assert len(calls) == 2 and len(more["x"]) > len(first["x"])
    calls.clear()
    assert np.array_equal(ds.build_dataset(1, cache=cache, n_frames=4, n_short=1)["x"], more["x"]) and calls == []
