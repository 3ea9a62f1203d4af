"""Hidden surfaces of the ``virtual`` renderer: each surface continued behind its occluder
by kriging along the edge normal (:class:`Continuation`), with the texture's correlation
estimated from the image (see :mod:`hdfd_cli.synth.defocus`).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from hdfd_cli.synth.virtual_views import edge_means

_LINE_SAMPLES = 6  # interior samples per continuation line


_LINE_START_PX = 2  # a line's first interior sample lies at most this far from its edge pixel


_CORRELATION_LAGS = 40  # texture correlation tapered to 0 at this lag, px


_CORRELATION_ANCHORS = 5000  # anchor pixels of the correlation estimate


_KRIGING_NUGGET = 1e-2  # relative noise on every sample: keeps the systems well conditioned


_DEPTH_STEP_PX = 0.25  # hidden depths are quantised to this for the weight tables


_MIXED_KAPPA = 4.0  # an edge pixel is "mixed" when it departs from its surface's continuation


_MIXED_TOLERANCE = 2e-3  # by more than KAPPA x the line's RMS step plus this (linear light)


class Continuation:
    """Colours of hidden surfaces: each surface continued behind its occluder by kriging.

    A disocclusion hole extends the surface of an edge pixel ``e`` (the farther of the two
    samples `Warper._fill` finds). The hidden point seen there lies at depth ``t`` behind
    ``e`` along the edge normal ``n`` (from the disparity gradient, pointing into ``e``'s
    surface). Its colour is predicted from the visible samples on the line ``e + k·n``
    (``e`` itself unless it looks mixed with the occluder, then up to `_LINE_SAMPLES` interior
    pixels of the same surface) by simple kriging around the surface's local mean, with the
    texture correlation estimated from the image itself along the image axis (x or y)
    nearer ``n`` (pooled over both, stripes along the edge look smooth across it and their
    last stripe was extrapolated far behind the edge). Near the edge the prediction follows
    the visible texture (gradients, oscillations); deeper it relaxes to the local mean, which
    is the best guess when nothing is known.

    Everything that does not depend on the view (normals, line samples, weights per depth) is
    computed once; `paint` only looks up weights by depth.
    """

    def __init__(
        self,
        image: np.ndarray,
        disp: np.ndarray,
        shift_px: np.ndarray,
        interior: np.ndarray,
        cell: float,
        max_depth_px: int,
    ):
        self.h, self.w = disp.shape
        edge = np.flatnonzero(~interior.ravel())
        self.index = np.full(disp.size, -1, dtype=np.int64)
        self.index[edge] = np.arange(edge.size)
        self.normal = _edge_normals(disp, edge)
        self.mean = edge_means(image, shift_px, cell, interior)
        reach = min(_CORRELATION_LAGS, max_depth_px + _LINE_START_PX + _LINE_SAMPLES + 2)
        # the correlation along the image axis nearer the edge normal (x, y): pooled over both,
        # a texture that is constant along the edge (stripes) looks smooth across it and the
        # continuation extrapolates its last stripe far behind the edge (issue 15)
        rho = _texture_correlation(image, disp, interior, reach)
        tables = np.stack([_kriging_tables(r, max_depth_px + 2) for r in rho])
        axis = (np.abs(self.normal[:, 1]) > np.abs(self.normal[:, 0])).astype(np.int64)
        self.depths = tables.shape[4]
        self.weights = tables.reshape(-1, tables.shape[5])  # row: config · depths + depth
        resid, config = self._lines(
            image.reshape(-1, 3), disp.ravel(), interior.ravel(), edge, tables, axis
        )
        self.resid = resid
        self.row0 = (
            np.ravel_multi_index(np.column_stack([axis, config]).T, tables.shape[:4]) * self.depths
        )
        # depth of a hole behind e = (e + s·u − hole)·n: the view-independent parts, in steps
        ey, ex = np.divmod(edge, self.w)
        nx, ny = self.normal[:, 0], self.normal[:, 1]
        s = shift_px.ravel()[edge].astype(np.float64)
        self.depth0 = ((ex * nx + ey * ny) / _DEPTH_STEP_PX + 0.5).astype(np.float32)
        self.snx = (s * nx / _DEPTH_STEP_PX).astype(np.float32)
        self.sny = (s * ny / _DEPTH_STEP_PX).astype(np.float32)
        self.nx = (nx / _DEPTH_STEP_PX).astype(np.float32)
        self.ny = (ny / _DEPTH_STEP_PX).astype(np.float32)

    def _lines(self, rgb, disp, interior, edge, tables, axis):
        """Residual samples ``(E, 1 + M, 3)`` (slot 0: the edge pixel) and table configs."""
        m = _LINE_SAMPLES
        ey, ex = np.divmod(edge, self.w)
        nx, ny = self.normal[:, 0], self.normal[:, 1]
        values = np.zeros((edge.size, m, 3), dtype=np.float32)
        count = np.zeros(edge.size, dtype=np.int64)
        start = np.zeros(edge.size, dtype=np.int64)
        alive = np.ones(edge.size, dtype=bool)
        for k in range(1, m + _LINE_START_PX + 1):
            sx = np.rint(ex + k * nx).astype(np.int64)
            sy = np.rint(ey + k * ny).astype(np.int64)
            inside = (sx >= 0) & (sx < self.w) & (sy >= 0) & (sy < self.h)
            idx = np.clip(sy, 0, self.h - 1) * self.w + np.clip(sx, 0, self.w - 1)
            ok = inside & interior[idx] & (np.abs(disp[idx] - disp[edge]) <= 1.0 + 0.15 * k)
            begin = (start == 0) & ok & (k <= _LINE_START_PX)
            start[begin] = k
            alive &= (start > 0) & ok | (start == 0) & (k < _LINE_START_PX)
            take = alive & (start > 0) & (count < m)
            values[take, count[take]] = rgb[idx[take]]
            count += take
        resid = np.zeros((edge.size, 1 + m, 3), dtype=np.float32)
        used = (np.arange(m)[None, :] < count[:, None])[:, :, None]
        resid[:, 1:] = (values - self.mean[:, None, :]) * used
        own = rgb[edge] - self.mean
        lag = np.maximum(start, 1) - 1
        predicted = np.einsum("ns,nsc->nc", tables[axis, 0, lag, count, 0], resid)
        steps = np.diff(values, axis=1) * used[:, 1:]
        rms_step = np.sqrt((steps**2).sum(axis=1) / np.maximum(count - 1, 1)[:, None])
        clean = (np.abs(own - predicted) <= _MIXED_KAPPA * rms_step + _MIXED_TOLERANCE).all(1)
        with_own = clean | (count == 0)
        resid[with_own, 0] = own[with_own]
        config = np.stack([with_own.astype(np.int64), lag, count], axis=1)
        return resid, config

    def paint(
        self, sample: np.ndarray, holes: np.ndarray, found: np.ndarray, ux: float, uy: float
    ) -> None:
        """Overwrite the colour of hole samples ``sample[holes]`` with the continuation."""
        k = self.index[found]
        sel = k >= 0  # holes extending an interior pixel are cracks: keep its own colour
        if not sel.any():
            return
        k, rows = k[sel], holes[sel]
        hy, hx = np.divmod(rows, self.w)
        step = self.depth0[k] + np.float32(ux) * self.snx[k] + np.float32(uy) * self.sny[k]
        step -= hx * self.nx[k] + hy * self.ny[k]
        step = np.clip(step, 0, self.depths - 1).astype(np.int64)  # +0.5 in depth0: rounding
        w = self.weights[self.row0[k] + step]
        colour = self.mean[k] + np.einsum("ns,nsc->nc", w, self.resid[k])
        block = np.empty((rows.size, 6), dtype=np.float32)
        block[:, 0:3] = colour
        np.multiply(colour, sample[rows, 6:7], out=block[:, 3:6])
        sample[rows, 0:6] = block


def _edge_normals(disp: np.ndarray, edge: np.ndarray) -> np.ndarray:
    """Unit normals ``(E, 2)`` (x, y) at edge pixels, pointing away from the nearer side."""
    d = np.ascontiguousarray(disp, dtype=np.float32)
    gx = cv2.Sobel(d, cv2.CV_32F, 1, 0, ksize=3).ravel()[edge]
    gy = cv2.Sobel(d, cv2.CV_32F, 0, 1, ksize=3).ravel()[edge]
    norm = np.maximum(np.hypot(gx, gy), 1e-12)
    return np.stack([-gx / norm, -gy / norm], axis=1).astype(np.float64)


def _texture_correlation(
    image: np.ndarray, disp: np.ndarray, interior: np.ndarray, lags: int
) -> np.ndarray:
    """Correlations ``ρ_x(τ), ρ_y(τ)`` ``(2, lags + 1)``, τ = 0…lags px, of the image texture
    within surfaces, along x and along y.

    From interior anchor pixels on a regular grid (about `_CORRELATION_ANCHORS` of them),
    pairs at horizontal (row 0) or vertical (row 1) lag τ count when both pixels are interior
    and their disparities agree to within ``0.5 + 0.15·τ`` px; colour residuals are taken from
    the anchors' mean. Tapered by ``cos²(π/2 · τ / _CORRELATION_LAGS)``. An untextured image
    (or axis) gives ``ρ = δ(τ)``.
    """
    h, w = disp.shape
    stride = max(1, int(math.sqrt(h * w / _CORRELATION_ANCHORS)))
    ay, ax = np.mgrid[0:h:stride, 0:w:stride]
    keep = interior[ay, ax]
    anchor_y, anchor_x = ay[keep][:, None], ax[keep][:, None]
    rgb, flat_int, flat_disp = image.reshape(-1, 3), interior.ravel(), disp.ravel()
    anchor = anchor_y * w + anchor_x
    a_rgb, a_disp = rgb[anchor], flat_disp[anchor]
    mean = a_rgb.mean(axis=(0, 1)) if a_rgb.size else np.zeros(3, np.float32)
    a_resid = a_rgb - mean
    tau = np.arange(lags + 1)
    num, den = np.zeros((2, lags + 1)), np.zeros((2, lags + 1))
    for axis, (py, px) in enumerate(
        ((anchor_y + 0 * tau, anchor_x + tau), (anchor_y + tau, anchor_x + 0 * tau))
    ):
        inside = (px < w) & (py < h)
        partner = np.minimum(py, h - 1) * w + np.minimum(px, w - 1)
        pair = inside & flat_int[partner]
        pair &= np.abs(flat_disp[partner] - a_disp) <= 0.5 + 0.15 * tau
        prod = ((rgb[partner] - mean) * a_resid).sum(axis=2)
        num[axis] = np.where(pair, prod, 0.0).sum(axis=0)
        den[axis] = pair.sum(axis=0)
    cov = num / np.maximum(den, 1.0)
    rho = np.zeros((2, lags + 1))
    rho[:, 0] = 1.0
    for axis in range(2):
        if cov[axis, 0] > 1e-12:
            rho[axis] = np.clip(cov[axis] / cov[axis, 0], -1.0, 1.0)
    return rho * np.cos(np.minimum(np.arange(lags + 1) / _CORRELATION_LAGS, 1.0) * math.pi / 2) ** 2


def _kriging_tables(rho: np.ndarray, max_depth_px: float) -> np.ndarray:
    """Simple-kriging weights ``(2, S, M + 1, T, 1 + M)`` for points behind an edge pixel.

    Index ``[with_own, lag, m, t]``: samples at 0 (the edge pixel, when ``with_own``) and at
    ``lag + 1 … lag + m`` along the normal; the target at ``−t·_DEPTH_STEP_PX``. The last
    axis is the weight of each residual slot (slot 0: the edge pixel).
    """
    m_max = _LINE_SAMPLES
    depths = np.arange(0.0, max_depth_px + _DEPTH_STEP_PX, _DEPTH_STEP_PX)
    lag_axis = np.arange(rho.size, dtype=np.float64)

    def corr(tau: np.ndarray) -> np.ndarray:
        return np.interp(np.abs(tau), lag_axis, rho, right=0.0)

    out = np.zeros((2, _LINE_START_PX, m_max + 1, depths.size, 1 + m_max))
    for with_own in (0, 1):
        for lag in range(_LINE_START_PX):
            for m in range(m_max + 1):
                pos = np.concatenate([[0.0] * with_own, lag + 1.0 + np.arange(m)])
                if pos.size == 0:
                    continue
                a = corr(pos[:, None] - pos[None, :]) + _KRIGING_NUGGET * np.eye(pos.size)
                b = corr(-depths[:, None] - pos[None, :])
                w = np.linalg.solve(a, b.T).T
                slots = ([0] if with_own else []) + list(range(1, m + 1))
                out[with_own, lag, m][:, slots] = w
    return out.astype(np.float32)
