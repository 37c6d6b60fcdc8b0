"""Configuration, overrides and presets."""
import pytest

from depthsync_tasks.method.config import PAPER_LATENT_ELEMENTS, Config
from depthsync_tasks.method.presets import get_preset, presets


def test_paper_preset_has_the_papers_values():
    c = get_preset("paper")
    assert c.sampler.num_steps == 5
    assert c.scale.enabled and c.geometry.enabled
    assert c.scale.steps == [-2, -1] and c.geometry.steps == [-2, -1]
    assert c.scale.lr == {"-2": 6e4, "-1": 1e6}
    assert (c.scale.max_iters, c.scale.decay, c.scale.decay_every, c.scale.early_stop) == (1000, 0.98, 100, 5e-4)
    assert c.scale.lr_mode == "paper"
    g = c.geometry
    assert g.lr == {"-2": 0.01, "-1": 0.02} and g.iters == 80
    assert g.betas == (0.9, 0.999) and g.weight_decay == 1e-4 and g.eta_min_factor == 0.01
    assert (g.w_reprojection, g.w_tracking, g.w_normal, g.w_smoothness) == (35, 2, 0.1, 1)
    assert g.reprojection_max_gap == 3 and g.resolution_factor == 1
    assert PAPER_LATENT_ELEMENTS == 90 * 4 * 56 * 80


def test_presets_differ_only_in_switches():
    p = presets()
    assert set(p) == {"baseline", "scale", "geometry", "paper", "lite", "fast", "post-scale", "post-geometry",
                      "post-both", "known-cameras", "tracked-cameras"}
    assert p["known-cameras"].post.anchor and not p["known-cameras"].scale.enabled
    assert p["known-cameras"].post.geometry and p["known-cameras"].geometry.poses == "input"
    assert not p["known-cameras"].geometry.enabled
    assert p["known-cameras"].geometry.resolution_factor == 2 and p["known-cameras"].geometry.lr["-1"] == 0.08
    anchored = ("known-cameras", "tracked-cameras")
    assert all(c.geometry.poses == "pnp" for n, c in p.items() if n not in anchored)
    assert not any(c.post.anchor for n, c in p.items() if n not in anchored)
    # tracked-cameras is known-cameras with the odometry's cameras; only the anchored presets check the rotation
    assert all(c.post.anchor_cameras == "input" and c.post.anchor_chain == "cameras" for n, c in p.items()
               if n != "tracked-cameras")
    tracks = p["known-cameras"].override({"post.anchor_cameras": "tracks"})
    assert tracks.window_hash() != p["known-cameras"].window_hash()
    same = tracks.override({"post.anchor_min_parallax_ratio": p["tracked-cameras"].post.anchor_min_parallax_ratio,
                            "post.anchor_edge_frames": p["tracked-cameras"].post.anchor_edge_frames})
    assert same.to_dict() | {"preset": "tracked-cameras"} == p["tracked-cameras"].to_dict()
    # the fusion of the chain's scales with the model's is an option in no preset (docs/measurements.md, "Fusing the
    # chain with the model's scale": it gained on the validation walks, not on the held-out ones), and only the stitch
    # reads it
    assert not any(c.stitch.scale_fusion for c in p.values())
    assert (p["tracked-cameras"].override({"stitch.scale_fusion": 1000.0}).window_hash()
            == p["tracked-cameras"].window_hash())
    assert all((c.post.anchor_min_parallax_ratio > 0) == (n in anchored) for n, c in p.items())
    # the pooled fit past a window's anchored frames is tracked-cameras' alone (known-cameras' keys unchanged)
    assert all((c.post.anchor_edge_frames > 0) == (n == "tracked-cameras") for n, c in p.items())
    # the converged adjustment and the anchoring changes measured with it are options, in no preset
    # (docs/measurements.md, "Converging the bundle adjustment": the validation walks did not favour them)
    assert not any(c.post.anchor_bridge or c.post.anchor_min_segment_frames for c in p.values())
    assert all(c.post.anchor_adjustment == "lbfgs" and c.post.anchor_link == "ratio" for c in p.values())
    lm = p["tracked-cameras"].override({"post.anchor_adjustment": "lm"})
    assert lm.window_hash() != p["tracked-cameras"].window_hash()
    assert "cameras from the tracks" in p["tracked-cameras"].summary()
    assert not p["baseline"].scale.enabled and not p["baseline"].geometry.enabled
    assert p["lite"].scale.steps == [-2] and not p["lite"].geometry.enabled
    assert p["post-both"].post.scale and p["post-both"].post.geometry
    # post-processing runs inside the window task, so it is part of the window hash
    assert len({c.window_hash() for c in p.values()}) == len(p)
    # the preset's name is not: a preset equal to another by value shares its windows
    assert Config(preset="x").override({}).window_hash() == Config(preset="paper").window_hash()


def test_override_by_dotted_key_and_roundtrip():
    c = get_preset("paper").override({"window.size": "60", "scale.lr": '{"-2": 1, "-1": 2}', "geometry.enabled": "off"})
    assert c.window.size == 60 and c.scale.lr == {"-2": 1.0, "-1": 2.0} and c.geometry.enabled is False
    assert Config.from_dict(c.to_dict()).to_dict() == c.to_dict()
    assert c.section_hash("window") != get_preset("paper").section_hash("window")
    assert c.section_hash("sampler") == get_preset("paper").section_hash("sampler")


def test_override_errors_name_the_key():
    with pytest.raises(KeyError, match="window.sise"):
        Config().override({"window.sise": 3})
    with pytest.raises(TypeError, match="window.size.*int"):
        Config().override({"window.size": "big"})
    with pytest.raises(KeyError, match="unknown preset 'fastest'"):
        get_preset("fastest")
