"""Colour shading and camera post-processing kernels (numba).

Shading is done in linear RGB: Lambert + hemispherical sky light with screen-space ambient
occlusion, Blinn-Phong specular with Fresnel, translucency (light through the berry when
the sun is behind it), waxy bloom on berries, wrinkles on withered ones, leaf veins,
bark striations, the checkerboard's print. The camera then applies depth-of-field blur
(layered, from the circle of confusion), glow around highlights, vignetting, exposure,
sensor noise and the sRGB curve.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(cache=True, inline="always")
def _fmix(h):
    h = h & 0xFFFFFFFF
    h ^= h >> 16
    h = (h * 0x85EBCA6B) & 0xFFFFFFFF
    h ^= h >> 13
    h = (h * 0xC2B2AE35) & 0xFFFFFFFF
    h ^= h >> 16
    return h


@nb.njit(cache=True, inline="always")
def _hash(ix, iy, iz, seed):
    """Hash of an integer lattice point to [0, 1] (murmur3 finaliser, chained)."""
    h = _fmix(seed * 0x9E3779B1 + 0x7F4A7C15)
    h = _fmix(h ^ (ix & 0xFFFFFFFF))
    h = _fmix(h ^ (iy & 0xFFFFFFFF))
    h = _fmix(h ^ (iz & 0xFFFFFFFF))
    return (h & 0xFFFFFF) / 16777215.0


@nb.njit(cache=True)
def vnoise(x, y, z, seed):
    """Trilinear value noise in [0, 1]."""
    ix, iy, iz = math.floor(x), math.floor(y), math.floor(z)
    fx, fy, fz = x - ix, y - iy, z - iz
    fx = fx * fx * (3 - 2 * fx)
    fy = fy * fy * (3 - 2 * fy)
    fz = fz * fz * (3 - 2 * fz)
    ix, iy, iz = int(ix), int(iy), int(iz)
    c000 = _hash(ix, iy, iz, seed)
    c100 = _hash(ix + 1, iy, iz, seed)
    c010 = _hash(ix, iy + 1, iz, seed)
    c110 = _hash(ix + 1, iy + 1, iz, seed)
    c001 = _hash(ix, iy, iz + 1, seed)
    c101 = _hash(ix + 1, iy, iz + 1, seed)
    c011 = _hash(ix, iy + 1, iz + 1, seed)
    c111 = _hash(ix + 1, iy + 1, iz + 1, seed)
    x00 = c000 + (c100 - c000) * fx
    x10 = c010 + (c110 - c010) * fx
    x01 = c001 + (c101 - c001) * fx
    x11 = c011 + (c111 - c011) * fx
    y0 = x00 + (x10 - x00) * fy
    y1 = x01 + (x11 - x01) * fy
    return y0 + (y1 - y0) * fz


@nb.njit(cache=True)
def fbm(x, y, z, seed):
    return 0.55 * vnoise(x, y, z, seed) + 0.3 * vnoise(2.1 * x, 2.1 * y, 2.1 * z, seed + 1) + \
        0.15 * vnoise(4.3 * x, 4.3 * y, 4.3 * z, seed + 2)


@nb.njit(parallel=True, cache=True)
def shade(zbuf, idbuf, nbuf, ao, ao_f, fx, fy, cx, cy, Rwc, Twc,
          kind, color, spec, shin, trans, tex_amp, tex_scale, bloom, wrinkle, geo,
          L, sun, amb, env_plain, env_rgb, seed, out):
    """Shade every canvas pixel into ``out`` (H, W, 3) float32 linear RGB.

    ``Rwc``/``Twc`` map camera-frame points to the world frame (for textures); ``L`` is the
    unit direction towards the sun in the camera frame; ``ao`` a low-resolution ambient
    occlusion map (factor ``ao_f`` smaller).
    """
    H, W = zbuf.shape
    ha, wa = ao.shape
    upx, upy, upz = -Rwc[1, 0], -Rwc[1, 1], -Rwc[1, 2]   # world up (-y) in the camera frame
    for v in nb.prange(H):
        for u in range(W):
            dx = (u - cx) / fx
            dy = (v - cy) / fy
            oid = idbuf[v, u]
            if oid < 0:
                # far background
                inv = 1.0 / math.sqrt(dx * dx + dy * dy + 1.0)
                el = (dx * upx + dy * upy + upz) * inv
                if env_plain:
                    out[v, u, 0] = env_rgb[0]
                    out[v, u, 1] = env_rgb[1]
                    out[v, u, 2] = env_rgb[2]
                elif el > 0.25 + 0.1 * vnoise(dx * 3, dy * 3, 0.0, seed + 7):
                    t = min(1.0, (el - 0.2) * 2)
                    out[v, u, 0] = (0.85 - 0.25 * t) * (amb[0] + 0.25 * sun[0])
                    out[v, u, 1] = (0.9 - 0.2 * t) * (amb[1] + 0.25 * sun[1])
                    out[v, u, 2] = (1.0 - 0.05 * t) * (amb[2] + 0.25 * sun[2])
                else:
                    nz = fbm(dx * 6.0, dy * 6.0, 0.5, seed + 11)
                    nz2 = fbm(dx * 14.0, dy * 14.0, 0.3, seed + 13)
                    g = 0.35 + 0.65 * nz2
                    lum = (amb[1] * 0.6 + sun[1] * 0.25) * g
                    out[v, u, 0] = (0.05 + 0.08 * nz) * lum
                    out[v, u, 1] = (0.10 + 0.05 * nz) * lum
                    out[v, u, 2] = (0.03 + 0.04 * nz) * lum
                continue
            z = zbuf[v, u]
            px, py, pz = dx * z, dy * z, z
            wx = Rwc[0, 0] * px + Rwc[0, 1] * py + Rwc[0, 2] * pz + Twc[0]
            wy = Rwc[1, 0] * px + Rwc[1, 1] * py + Rwc[1, 2] * pz + Twc[1]
            wz = Rwc[2, 0] * px + Rwc[2, 1] * py + Rwc[2, 2] * pz + Twc[2]
            nx, ny, nz = nbuf[v, u, 0], nbuf[v, u, 1], nbuf[v, u, 2]
            inv = 1.0 / math.sqrt(px * px + py * py + pz * pz)
            vx, vy, vz = -px * inv, -py * inv, -pz * inv
            ndv = nx * vx + ny * vy + nz * vz
            if ndv < 0:
                nx, ny, nz, ndv = -nx, -ny, -nz, -ndv
            k = kind[oid]
            cr, cg, cb = color[oid, 0], color[oid, 1], color[oid, 2]
            ts = tex_scale[oid]
            sd = oid * 7 + seed
            if k == 0:
                tex = 1.0 + tex_amp[oid] * (2.0 * (0.65 * vnoise(wx * ts, wy * ts, wz * ts, sd)
                                                   + 0.35 * vnoise(3.1 * wx * ts, 3.1 * wy * ts, 3.1 * wz * ts, sd + 1)) - 1.0)
            elif k == 7:  # far canopy: blotchy foliage, rotated lattice to hide its axes
                qx = (0.8 * wx + 0.6 * wz) * ts
                qy = (0.5 * wy - 0.3 * wx + 0.4 * wz) * ts * 1.6
                qz = (-0.6 * wx + 0.8 * wz) * ts
                tex = 1.0 + tex_amp[oid] * (2.0 * fbm(qx + 0.37 * qy, qy - 0.21 * qx, qz, sd) - 1.0)
            else:
                tex = 1.0 + tex_amp[oid] * (2.0 * vnoise(wx * ts, wy * ts, wz * ts, sd) - 1.0)
            if k == 3:  # leaf veins
                g0 = geo[oid]
                qx, qy, qz = wx - g0[0], wy - g0[1], wz - g0[2]
                s = qx * g0[3] + qy * g0[4] + qz * g0[5]
                q = qx * g0[6] + qy * g0[7] + qz * g0[8]
                rr = math.sqrt(s * s + q * q)
                th = math.atan2(q, s)
                vein = 0.0
                for kk in range(5):
                    a0 = 0.5 * math.pi + (kk - 2) * 1.2566
                    dth = th - a0
                    dth = (dth + math.pi) % (2 * math.pi) - math.pi
                    dd = abs(dth) * rr
                    wv = 0.0012 * (1.0 - min(rr / 0.12, 1.0)) + 0.0003
                    if dd < wv:
                        vein = max(vein, 1.0 - dd / wv)
                cr = cr * (1 + 0.6 * vein)
                cg = cg * (1 + 0.45 * vein)
                cb = cb * (1 + 0.2 * vein)
            elif k == 5:  # checkerboard print
                g0 = geo[oid]
                qx, qy, qz = wx - g0[0], wy - g0[1], wz - g0[2]
                s = qx * g0[3] + qy * g0[4] + qz * g0[5]
                q = qx * g0[6] + qy * g0[7] + qz * g0[8]
                sq, nc, nr = g0[9], g0[10], g0[11]
                i = math.floor(s / sq + nc / 2.0)
                j = math.floor(q / sq + nr / 2.0)
                if 0 <= i < nc and 0 <= j < nr and (int(i) + int(j)) % 2 == 0:
                    cr, cg, cb = 0.012, 0.012, 0.013
            elif k == 2:  # bark / cane striations along the object
                tex *= 0.8 + 0.4 * vnoise(wx * 900.0, wy * 40.0, wz * 900.0, sd + 3)
            if wrinkle[oid] > 0:
                w = fbm(wx * 2500.0, wy * 2500.0, wz * 2500.0, sd + 5)
                tex *= 1.0 - wrinkle[oid] * max(0.0, 0.55 - w) * 1.6
            cr *= tex
            cg *= tex
            cb *= tex
            bl = bloom[oid]
            if bl > 0:
                m = bl * (0.35 + 0.4 * (1.0 - ndv))
                cr = cr * (1 - m) + m * 0.30
                cg = cg * (1 - m) + m * 0.33
                cb = cb * (1 - m) + m * 0.42
            # lighting
            ia = ao[min(v // ao_f, ha - 1), min(u // ao_f, wa - 1)]
            hemi = 0.6 + 0.4 * (nx * upx + ny * upy + nz * upz)
            ndl = nx * L[0] + ny * L[1] + nz * L[2]
            tl = trans[oid]
            wrap = 0.6 * tl
            dif = max((ndl + wrap) / (1.0 + wrap), 0.0) * (0.4 + 0.6 * ia)
            # light diffusing through a translucent object when the sun is behind it
            back = max(-(L[0] * vx + L[1] * vy + L[2] * vz), 0.0)
            tr = tl * back * (0.5 + 0.5 * ndv) * (0.3 + 0.7 * ia)
            r_ = cr * (amb[0] * hemi * ia + sun[0] * dif) + tr * sun[0] * cr * 1.2
            g_ = cg * (amb[1] * hemi * ia + sun[1] * dif) + tr * sun[1] * cg * 1.2
            b_ = cb * (amb[2] * hemi * ia + sun[2] * dif) + tr * sun[2] * cb * 0.8
            hx, hy, hz = L[0] + vx, L[1] + vy, L[2] + vz
            hn = math.sqrt(hx * hx + hy * hy + hz * hz) + 1e-12
            ndh = max((nx * hx + ny * hy + nz * hz) / hn, 0.0)
            fres = 0.04 + 0.96 * (1.0 - ndv) ** 5
            sp = spec[oid] * (1.0 - 0.5 * bl)
            s1 = sp * (ndh ** (shin[oid] * (1.0 - 0.6 * bl))) * (1.0 if ndl > 0 else 0.0) * (0.5 + 0.5 * ia)
            s2 = sp * 0.25 * fres * ia
            out[v, u, 0] = r_ + s1 * sun[0] + s2 * amb[0]
            out[v, u, 1] = g_ + s1 * sun[1] + s2 * amb[1]
            out[v, u, 2] = b_ + s1 * sun[2] + s2 * amb[2]


@nb.njit(cache=True, inline="always")
def _bilinear(img, f, v, u, c):
    h, w = img.shape[0], img.shape[1]
    y = (v + 0.5) / f - 0.5
    x = (u + 0.5) / f - 0.5
    y = min(max(y, 0.0), h - 1.0)
    x = min(max(x, 0.0), w - 1.0)
    y0, x0 = int(y), int(x)
    y1, x1 = min(y0 + 1, h - 1), min(x0 + 1, w - 1)
    ay, ax = y - y0, x - x0
    return ((img[y0, x0, c] * (1 - ax) + img[y0, x1, c] * ax) * (1 - ay)
            + (img[y1, x0, c] * (1 - ax) + img[y1, x1, c] * ax) * ay)


@nb.njit(cache=True)
def srgb_lut(n):
    lut = np.empty(n + 1, np.float32)
    for i in range(n + 1):
        x = i / n
        lut[i] = 12.92 * x if x <= 0.0031308 else 1.055 * x ** (1.0 / 2.4) - 0.055
    return lut


@nb.njit(parallel=True, cache=True)
def finish(img, sigma, L1, L2, L3, L4, glow, glow_f, gain, vignette, noise_std, seed, cx, cy, out):
    """Depth of field + glow + vignette + exposure + noise + sRGB -> ``out`` uint8 BGR.

    ``img`` (H, W, 3) linear RGB; ``sigma`` (Hs, Ws) blur in full-resolution pixels (low
    resolution, sampled by block); ``L1..L4`` blurred copies at 1/2, 1/4, 1/8, 1/16 with
    blur sigmas 2, 5, 12, 30 px; ``glow`` at 1/``glow_f``.
    """
    H, W = img.shape[0], img.shape[1]
    hs, ws = sigma.shape
    fs = H // hs if hs > 0 else 1
    rn = 1.0 / (cx * cx + cy * cy)
    NL = 4096
    lut = srgb_lut(NL)
    for v in nb.prange(H):
        for u in range(W):
            s = sigma[min(v // fs, hs - 1), min(u // fs, ws - 1)]
            rr = ((u - cx) ** 2 + (v - cy) ** 2) * rn
            g = gain * (1.0 - vignette * rr)
            nsd = _fmix(_fmix(seed * 0x9E3779B1 + v) ^ u)
            for c in range(3):
                if s <= 0.5:
                    val = img[v, u, c]
                elif s < 2.0:
                    a = (s - 0.5) / 1.5
                    val = img[v, u, c] * (1 - a) + _bilinear(L1, 2, v, u, c) * a
                elif s < 5.0:
                    a = (s - 2.0) / 3.0
                    val = _bilinear(L1, 2, v, u, c) * (1 - a) + _bilinear(L2, 4, v, u, c) * a
                elif s < 12.0:
                    a = (s - 5.0) / 7.0
                    val = _bilinear(L2, 4, v, u, c) * (1 - a) + _bilinear(L3, 8, v, u, c) * a
                else:
                    a = min((s - 12.0) / 18.0, 1.0)
                    val = _bilinear(L3, 8, v, u, c) * (1 - a) + _bilinear(L4, 16, v, u, c) * a
                gl = glow[min(v // glow_f, glow.shape[0] - 1), min(u // glow_f, glow.shape[1] - 1), c]
                val = (val + gl) * g
                val = val / (1.0 + 0.15 * val)
                val = min(max(val, 0.0), 1.0)
                sv = lut[int(val * NL + 0.5)]
                nsd = _fmix(nsd + c + 1)
                n1 = (nsd & 0x3FF) + ((nsd >> 10) & 0x3FF) + ((nsd >> 20) & 0x3FF)
                n = (n1 / 1023.0 - 1.5) * 2.0
                sv = sv * 255.0 + n * noise_std * (0.5 + 0.8 * math.sqrt(max(sv, 0.0)))
                sv = min(max(sv + 0.5, 0.0), 255.0)
                out[v, u, 2 - c] = np.uint8(sv)
