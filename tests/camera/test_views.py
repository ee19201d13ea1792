"""Virtual perspective views of the MID fisheye (the detector backends look through them)."""

from __future__ import annotations

import numpy as np

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.camera.views import ViewLayout, lower_field_views, view_rotation, view_towards


def test_view_round_trip_and_rotation(mid_camera: KannalaBrandt) -> None:
    rng = np.random.default_rng(0)
    for view in lower_field_views() + [view_towards(np.array([0.3, 0.8, 0.2]), 70.0, 200)]:
        np.testing.assert_allclose(view.fish_from_view @ view.fish_from_view.T, np.eye(3), atol=1e-12)
        uv = rng.uniform(0, view.size - 1, (200, 2))
        fish, ok = view.to_fisheye(uv, mid_camera)
        back, ok2 = view.from_fisheye(fish, mid_camera)
        assert ok.all() and ok2.all()
        np.testing.assert_allclose(back, uv, atol=1e-6)
    # Yaw + looks to the image right, pitch + to the image bottom.
    z = view_rotation(30, 0) @ np.array([0, 0, 1.0])
    assert z[0] > 0.49 and abs(z[1]) < 1e-12
    z = view_rotation(0, 30) @ np.array([0, 0, 1.0])
    assert z[1] > 0.49 and abs(z[0]) < 1e-12


def test_view_image_samples_the_fisheye(mid_camera: KannalaBrandt) -> None:
    # A fisheye image whose value encodes the ray direction: the view must see its own rays.
    rays, ok = mid_camera.pixel_grid_rays()
    img = np.zeros((mid_camera.height, mid_camera.width, 3), np.uint8)
    img[..., 0] = np.clip((rays[..., 0] + 1) * 127.5, 0, 255).astype(np.uint8)
    img[..., 1] = np.clip((rays[..., 1] + 1) * 127.5, 0, 255).astype(np.uint8)
    for view in lower_field_views(ViewLayout(size=64)):
        out = view.render(img, mid_camera)
        g = np.arange(8, 64, 16)
        uu, vv = np.meshgrid(g, g)
        r = view.view_rays(np.stack([uu, vv], -1).astype(float)) @ view.fish_from_view.T
        np.testing.assert_allclose(out[vv, uu, 0], (r[..., 0] + 1) * 127.5, atol=3.0)
        np.testing.assert_allclose(out[vv, uu, 1], (r[..., 1] + 1) * 127.5, atol=3.0)
