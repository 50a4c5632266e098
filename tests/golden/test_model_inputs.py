"""The model refuses bad input with a message that names the problem (the official code would
silently ignore a misspelled key — upstream issue #32 — or fail deep inside)."""

import numpy as np
import pytest
import torch

from golden import load_case, model, views_of
from wm_core.models.worldmirror import InputError


@pytest.fixture(scope="module")
def m():
    return model("public")


@pytest.fixture
def views():
    return views_of(load_case("public", "cases_n3_all.npz"))


def run(m, views, flags=(0, 0, 0)):
    with torch.no_grad():
        return m(views, cond_flags=list(flags))


def test_unknown_key_is_named_with_a_suggestion(m, views):
    views["camera_pose"] = views.pop("camera_poses")
    with pytest.raises(InputError, match=r"unknown views key 'camera_pose' \(did you mean 'camera_poses'\?\)"):
        run(m, views)


@pytest.mark.parametrize("key,shape,expected", [
    ("img", (1, 3, 42, 56), r"views\['img'\] must be \[B, S, 3, H, W\], got shape \[1, 3, 42, 56\]"),
    ("img", (1, 3, 4, 42, 56), r"views\['img'\] must be \[B, S, 3, H, W\]"),
    ("camera_poses", (1, 3, 3, 4), r"views\['camera_poses'\] must have shape \[1, 3, 4, 4\], got \[1, 3, 3, 4\]"),
    ("camera_intrs", (1, 2, 3, 3), r"views\['camera_intrs'\] must have shape \[1, 3, 3, 3\], got \[1, 2, 3, 3\]"),
    ("depthmap", (1, 3, 42), r"views\['depthmap'\] must be \[B=1, S=3, h, w\], got shape \[1, 3, 42\]"),
])
def test_wrong_shapes(m, views, key, shape, expected):
    views[key] = torch.rand(shape)
    with pytest.raises(InputError, match=expected):
        run(m, views, (1, 1, 1))


def test_integer_image_is_refused(m, views):
    views["img"] = (views["img"] * 255).to(torch.uint8)
    with pytest.raises(InputError, match=r"views\['img'\] must have a floating dtype .*got torch.uint8"):
        run(m, views)


def test_integer_prior_is_refused(m, views):
    views["depthmap"] = views["depthmap"].to(torch.int32)
    with pytest.raises(InputError, match=r"views\['depthmap'\] must have a floating dtype"):
        run(m, views, (0, 1, 0))


@pytest.mark.parametrize("flags,key", [((1, 0, 0), "camera_poses"), ((0, 1, 0), "depthmap"),
                                       ((0, 0, 1), "camera_intrs")])
def test_flag_without_its_prior(m, views, flags, key):
    del views[key]
    with pytest.raises(InputError, match=f"cond_flags asks for '{key}'.*views has no '{key}'"):
        run(m, views, flags)


@pytest.mark.parametrize("H,W", [(40, 56), (42, 50), (0, 56)])
def test_size_not_a_multiple_of_the_patch(m, H, W):
    with pytest.raises(InputError, match=f"multiples of 14, got H={H}, W={W}"):
        run(m, {"img": torch.rand(1, 2, 3, H, W)})


@pytest.mark.parametrize("flags", [(1, 0), (2, 0, 0), "abc"])
def test_bad_flags(m, views, flags):
    with pytest.raises(InputError, match="cond_flags must be 3 values"):
        with torch.no_grad():
            m(views, cond_flags=flags)


def test_missing_image_and_non_dict(m):
    with pytest.raises(InputError, match="views must contain 'img'"):
        run(m, {})
    with pytest.raises(InputError, match="views must be a dict"):
        run(m, [torch.rand(1, 1, 3, 28, 28)])


def test_numpy_inputs_and_flag_arrays_are_accepted(m):
    case = load_case("public", "cases_n3_all.npz")
    numpy_views = {k[3:]: v for k, v in case.items() if k.startswith("in_") and k != "in_cond_flags"}
    out = m(numpy_views, cond_flags=case["in_cond_flags"])  # no torch.no_grad(): the sketch in FORMAT.md
    np.testing.assert_allclose(out["depth"].numpy(), case["out_depth"], rtol=1e-4, atol=1e-4)
    assert not out["depth"].requires_grad  # built for inference: numpy() works without .detach()
