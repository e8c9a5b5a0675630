"""Spheres before a plane, ray-cast analytically into a pinhole camera: the scenes of the IR-dome
and the saturated-void tests."""

import numpy as np


def cast(spheres, H, W, F, cx, cy, plane_z, plane_albedo):
    """``(t, cos, albedo, rays)`` per pixel of spheres ``[(centre, radius, albedo)]`` before a plane
    at depth ``plane_z`` facing the camera: the range along the pixel's unit ray ``rays`` (H, W, 3)
    to the nearest surface, the cosine of the incidence there and that surface's albedo
    (``plane_albedo``: the plane's, a number or an (H, W) map)."""
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    d = np.stack([(uu - cx) / F, (vv - cy) / F, np.ones((H, W))], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    t = plane_z / d[..., 2]
    cos = d[..., 2].copy()
    alb = np.broadcast_to(np.asarray(plane_albedo, np.float64), (H, W)).copy()
    for c, r, a in spheres:
        c = np.asarray(c, float)
        b = d @ c
        disc = b ** 2 - (c @ c - r ** 2)
        ts = np.where(disc > 0, b - np.sqrt(np.maximum(disc, 0)), np.inf)
        hit = ts < t
        n = (d * np.where(hit, ts, 0)[..., None] - c) / r
        t = np.where(hit, ts, t)
        cos = np.where(hit, -np.sum(n * d, axis=-1), cos)
        alb = np.where(hit, a, alb)
    return t, cos, alb, d
