"""The measurements behind the choices of docs/method.md, "Hard densities" (about two minutes on two cores).

``python docs/scripts/hard_density_choices.py``

1. The density of a vertex's dual cell: point value, mean everywhere, and the limiter with several delta0,
   on the BFO exact map and on the ramp 1 + x (max vertex errors), and on 1 + 200 x (kappa, tangled cells).
2. The error estimate: the chosen one (all vertices, cubic-interpolated N/2 map, Richardson /3) against
   comparing at the common vertices only, on the BFO map and the ramps.
"""

import warnings

import numpy as np

import mkgrid
from mkgrid import averaging
from mkgrid.examples import exact_map
from mkgrid.grid import Grid

warnings.simplefilter("ignore")
EM = exact_map(2)


def ramp_exact(s, K):
    return (np.sqrt(1 + 2 * K * s * (1 + K / 2)) - 1) / K


def with_limiter(delta0, face_delta0):
    """Solve with DualCellAverage's limiter parameters replaced (delta0 -> 0: the mean everywhere)."""
    original = averaging.DualCellAverage.__init__

    def init(self, grid, density, **kw):
        original(self, grid, density, delta0=delta0, face_delta0=face_delta0, screen=0.0 if delta0 < 1e-6 else 0.08)

    return original, init


def errors(label, **solve_options):
    bfo = []
    for n in (16, 32, 64):
        r = mkgrid.solve(EM.density, n=n, **solve_options)
        bfo.append(np.abs(r.vertices - EM.gradient(Grid(n, 2).points)).max())
    ramp = []
    for n in (32, 64):
        r = mkgrid.solve("1+x", n=n, **solve_options)
        ramp.append(np.abs(r.vertices[:, 0, 0] - ramp_exact(np.linspace(0, 1, n + 1), 1.0)).max())
    steep = mkgrid.solve("1+200*x", n=32, **solve_options)
    print(f"| {label} | {' / '.join(f'{e:.2e}' for e in bfo)} | {' / '.join(f'{e:.2e}' for e in ramp)} | "
          f"{steep.kappa:.2g} | {steep.diagnostics.tangled_cells} |")


def main():
    print("| density of a vertex | BFO max error N = 16/32/64 | 1 + x max error N = 32/64 | kappa (1+200x, 32) "
          "| tangled |\n|---|---|---|---|---|")
    errors("point value (thesis)", average_density=False)
    for delta0, face in ((1e-9, 1e-9), (0.02, 0.02), (0.3, 0.3), (0.3, 0.05)):
        original, init = with_limiter(delta0, face)
        averaging.DualCellAverage.__init__ = init
        try:
            label = "mean everywhere" if delta0 < 1e-6 else f"limiter delta0 = {delta0}, faces {face}"
            errors(label)
        finally:
            averaging.DualCellAverage.__init__ = original

    print("\n| case | N | true | chosen estimate / true | common vertices only / true |\n|---|---|---|---|---|")
    cases = [("BFO", EM.density, lambda r: np.abs(r.vertices - EM.gradient(Grid(r.n, 2).points)).max())]
    for K in (1.0, 200.0):
        cases.append((f"1 + {K:g} x", f"1+{K}*x", lambda r, K=K: np.abs(
            r.vertices[:, 0, 0] - ramp_exact(np.linspace(0, 1, r.n + 1), K)).max()))
    for label, dens, truth in cases:
        for n in (16, 32, 64):
            r, coarse = mkgrid.solve(dens, n=n), mkgrid.solve(dens, n=n // 2)
            true = truth(r)
            common = np.abs(r.vertices[::2, ::2] - coarse.vertices).max() / 3
            print(f"| {label} | {n} | {true:.2e} | {r.estimated_error / true:.2f} | {common / true:.2f} |")


if __name__ == "__main__":
    main()
