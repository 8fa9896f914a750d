"""Readings of the thesis's displacement column (4.1) tried against Table 4.1 (see docs/method.md)."""

import numpy as np

import mkgrid

THESIS = {10: 0.0530, 20: 0.0567, 40: 0.0585, 80: 0.0594}  # Table 4.1, column sqrt(d)

for n, thesis in THESIS.items():
    r = mkgrid.solve(1, n=n)
    d2 = np.sum((r.vertices - r.grid.points) ** 2, axis=-1)
    h = 1.0 / n
    variants = {
        "(4.1) d^(1/2)": np.sqrt(d2.sum() * h * h),
        "interior only": np.sqrt(d2[1:-1, 1:-1].sum() * h * h),
        "half": np.sqrt(d2.sum() * h * h) / 2,
        "mean |x'-x|": np.sqrt(d2).mean(),
        "d": d2.sum() * h * h,
        "sqrt(sum)h^2": np.sqrt(d2.sum()) * h * h,
    }
    print(n, f"thesis {thesis:.4f}", "  ".join(f"{k} {v:.4f}" for k, v in variants.items()))
