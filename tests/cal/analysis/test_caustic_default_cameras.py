"""The default Bubble Box cameras: the paper's numbers, and every pixel sees the water."""
import numpy as np
import pytest

from bubblebox_cal.simulation import default_cameras as dc


def _border_pixels(cam, n=17):
    W, H = cam.width, cam.height
    u = np.linspace(-0.5, W - 0.5, n)
    v = np.linspace(-0.5, H - 0.5, n)
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu.ravel(), vv.ravel()], axis=1)


@pytest.mark.parametrize("name", ["flatport", "dome", "gopro"])
def test_every_pixel_sees_the_water(name):
    cam = dc.default_camera(name)
    o, d, valid = cam.backproject_valid(_border_pixels(cam))
    assert valid.all()
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    assert (d[:, 2] > 0).all()


def test_bubblebox_field_of_view_is_70_degrees_in_air():
    lens = dc.bubblebox_lens()
    assert (lens.width, lens.height) == (1024, 1024)
    cy = lens.intrinsics()[3]
    left, _ = lens.unproject(np.array([[-0.5, cy]]))
    right, _ = lens.unproject(np.array([[1023.5, cy]]))
    fov = np.degrees(np.arccos(np.clip(left[0] @ right[0], -1, 1)))
    assert 68.0 < fov < 72.0


def test_flat_port_snell_invariant_through_the_whole_stack():
    """Air -> glass -> water -> acrylic -> water: n sin(angle to the normal) is the same first and last."""
    cam = dc.bubblebox_flatport_camera()
    px = _border_pixels(cam, 9)
    d_air, _ = cam.lens.unproject(px)
    _, d_w, _ = cam.backproject_valid(px)
    n = cam.housing.normal
    s_air = np.linalg.norm(np.cross(d_air, n), axis=1)
    s_w = np.linalg.norm(np.cross(d_w, n), axis=1)
    assert np.allclose(1.0 * s_air, dc.TANK_WATER_INDEX * s_w, atol=1e-12)
    # the corridor starts 10 cm + 6 mm acrylic from the projection centre along the normal (paper: 10 cm)
    o, _, _ = cam.backproject_valid(px)
    assert np.allclose(o @ n, 0.106, atol=1e-12)


def test_dome_is_slightly_decentred_and_ten_centimetres():
    cam = dc.bubblebox_dome_camera()
    h = cam.housing
    assert abs(2 * h.outer_radius - 0.100) < 1e-12
    assert 0 < np.linalg.norm(h.centre) < 0.002


def test_outer_index_is_a_condition():
    cam = dc.bubblebox_flatport_camera(outer_index=1.3400)
    assert cam.housing.outer_index == 1.3400
    with pytest.raises(KeyError, match="flatport"):
        dc.default_camera("nope")
