"""The kernel's float32 segment integral against adaptive quadrature (DESIGN.md 4.2)."""

import numpy as np

from radfoam_cl.reference.tet_render import segment_psi
from radfoam_cl.rendering import segment_integral


def test_segment_integral_matches_quadrature_on_log_grid(device):
    grid = np.concatenate([[0.0], np.logspace(-6, 4, 21)])
    a, b = np.meshgrid(grid, grid)
    a, b = a.ravel(), b.ravel()
    # a = b exactly, and a = b up to float32 rounding, are in the grid's diagonal and here:
    a = np.concatenate([a, [3.0, 8.0, 40.0, 1e3]])
    b = np.concatenate([b, np.nextafter(np.float32([3.0, 8.0, 40.0, 1e3]), np.float32(1e9))])
    out = segment_integral(a, b, device=device).astype(np.float64)
    assert np.isfinite(out).all()
    for i, (ai, bi) in enumerate(
        zip(
            a.astype(np.float32).astype(np.float64),
            b.astype(np.float32).astype(np.float64),
            strict=True,
        )
    ):
        psi, one_minus_psi, zeta = segment_psi(ai, bi)
        got_psi, got_one_minus_psi, got_zeta, got_psi_minus_zeta = out[i]
        context = f"a={ai:g} b={bi:g}"
        assert abs(got_psi - psi) <= 1e-6 + 1e-5 * psi, context
        assert abs(got_one_minus_psi - one_minus_psi) <= 1e-9 + 1e-5 * one_minus_psi, context
        # exp(-x) in float32 carries the rounding of x: relative error ~ x * 6e-8.
        thickness = 0.5 * (ai + bi)
        assert abs(got_zeta - zeta) <= 1e-30 + 2e-7 * (1.0 + thickness) * zeta, context
        assert abs(got_psi_minus_zeta - (psi - zeta)) <= 1e-7 + 1e-4 * (psi - zeta), context
        # Bounds the compositing relies on: 0 <= zeta <= psi <= 1.
        assert 0.0 <= got_zeta <= got_psi + 1e-7 <= 1.0 + 1e-7, context
