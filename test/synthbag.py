"""Tiny hand-made RGB-D bags for tests that must not depend on the simulator.

A plane of touching spheres (berries) 0.25 m in front of a note10-like depth camera,
rendered analytically: the ToF reads each sphere's true surface, so every berry is a
bump toward the camera with its apex at the sphere's nearest point.
"""

from __future__ import annotations

import numpy as np

from grape_yield_ros.core.types import Calibration, CameraModel


def small_calibration(color_w=1008, color_h=756) -> Calibration:
    depth = CameraModel(640, 480, [[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    f = 500.0 * color_w / 640 * 1.05
    color = CameraModel(color_w, color_h, [[f, 0, (color_w - 1) / 2], [0, f, (color_h - 1) / 2], [0, 0, 1]])
    a = np.deg2rad(0.5)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return Calibration(color, depth, R, [0.012, 0.001, 0.0])


def sphere_grid(nx=6, ny=5, radius=0.007, z=0.25):
    xs = (np.arange(nx) - (nx - 1) / 2) * 2 * radius * 1.02
    ys = (np.arange(ny) - (ny - 1) / 2) * 2 * radius * 1.02
    return np.array([(x, y, z) for y in ys for x in xs]), radius


def render_depth(centres, radius, cam: CameraModel, background_m=0.0):
    """Ray-cast spheres (and an optional background plane) -> depth (H, W) float32 m (NaN none)."""
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u, float)], -1)
    n = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    best = np.full(u.shape, np.inf)
    for c in centres:
        b = n @ c
        disc = b * b - (c @ c - radius * radius)
        t = b - np.sqrt(np.where(disc > 0, disc, np.nan))
        with np.errstate(invalid="ignore"):
            best = np.where((disc > 0) & (t < best), t, best)
    z = best * n[..., 2]
    if background_m:
        z = np.where(np.isfinite(z), z, background_m)
    return np.where(np.isfinite(z), z, np.nan).astype(np.float32)


def write_note10_bag(path, frames=2, period_ns=200_000_000, color_offset_ns=5_000_000, truncate_last=False):
    """A note10 bag of ``frames`` identical captures of the sphere grid; returns (calib, centres, radius)."""
    import cv2

    from grape_yield_ros.bag.writer import InputBagWriter

    calib = small_calibration()
    centres, r = sphere_grid()
    depth = render_depth(centres, r, calib.depth)
    conf = np.where(np.isfinite(depth), 0.9, 0.0).astype(np.float32)
    img = np.full((calib.color.height, calib.color.width, 3), (40, 160, 120), np.uint8)
    cv2.circle(img, (500, 380), 200, (60, 200, 170), -1)
    with InputBagWriter(path, "note10", calib) as w:
        for i in range(frames):
            t = 1_700_000_000_000_000_000 + i * period_ns
            w.write_depth(t, depth, confidence=conf)
            w.write_color(t + color_offset_ns, img)
    return calib, centres, r
