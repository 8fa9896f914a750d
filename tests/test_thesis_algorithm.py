"""Algorithm 1 (method ``thesis``): every branch of the lambda update, steps 5/7/11, the presets, the options.

Runs are small (N = 8, 2-D) and watched through the algorithm's ``observer``
hook, so that the tests see each trial: its lambda, whether it was accepted,
rejected (lambda amplified, retried from the same iterate) or accepted at
lambda_max.
"""

import json
from dataclasses import replace

import numpy as np
import pytest

import mkgrid
from mkgrid import cli
from mkgrid.examples import example
from mkgrid.grid import Grid
from mkgrid.linalg import make_linear_solver
from mkgrid.solvers.options import ThesisOptions, make_options
from mkgrid.solvers.problem import Problem
from mkgrid.solvers.status import Status
from mkgrid.solvers.thesis import NORMS, STOPPING, Reading, thesis_algorithm


class Watch:
    """Records the observer's events: iterates (m, R), trials (m, lambda, step) and decisions."""

    def __init__(self):
        self.iterates, self.trials, self.decisions = [], [], []

    def __call__(self, event, **d):
        if event == "iterate":
            prev = None if d["previous"] is None else d["previous"].copy()
            self.iterates.append((d["m"], d["state"].value.copy(), prev, d["fevals"]))
        elif event == "trial":
            self.trials.append((d["m"], d["lam"], d["step"].copy()))
        else:
            self.decisions.append((d["m"], d["lam"], d["decision"], d["value"].copy()))


def run(number=1, n=8, reading=None, **options):
    ex = example(number)
    grid = Grid(n, ex.dim)
    problem = Problem(grid, ex.density.normalized())
    opts = ThesisOptions(**options)
    watch = Watch()
    out = thesis_algorithm(problem, opts, np.zeros(grid.shape), make_linear_solver("direct", grid),
                           reading=reading, observer=watch)
    return out, watch, opts


def check_counts(out, watch):
    """Function evaluations = evaluated trials; iterations = accepted ones; history = one record per iterate."""
    accepted = [d for d in watch.decisions if d[2] in ("accept", "cap")]
    assert out.fevals == len(watch.decisions)
    assert out.iterations == len(accepted) == len(out.history) - 1
    assert [r.iteration for r in out.history] == list(range(out.iterations + 1))
    assert out.fevals - out.iterations == sum(d[2] == "reject" for d in watch.decisions)
    assert [r.function_evaluations for r in out.history[:-1]] == [it[3] for it in watch.iterates[1:]]
    assert out.history[-1].function_evaluations == out.fevals


# ---------------------------------------------------------------------------
# the lambda update, branch by branch
# ---------------------------------------------------------------------------

def test_damping_to_lambda_min_then_held():
    """Accepted decreases damp lambda by lam_damp until lam_min (Table 4.1: 1e3, 1e2, 1e2, ...; 4.3: ..., 10)."""
    out, watch, _ = run(1, maxiter=6)
    assert [t[1] for t in watch.trials] == [1e3, 1e2, 1e2, 1e2, 1e2, 1e2]
    assert all(d[2] == "accept" for d in watch.decisions)
    out, watch, _ = run(3, maxiter=6, **example(3).thesis_options)
    assert [t[1] for t in watch.trials] == [1e3, 1e2, 10, 10, 10, 10]
    assert [r.lam for r in out.history[:-1]] == [1e3, 1e2, 10, 10, 10, 10]
    # off the grid lam_min * 10^k: never below lam_min
    out, watch, _ = run(1, maxiter=3, lam=150.0, lam_min=100.0)
    assert [t[1] for t in watch.trials] == [150.0, 100.0, 100.0]
    check_counts(out, watch)


def test_rejection_retries_from_the_same_iterate():
    """A start lambda small enough to be rejected: the trial is redone from U(m) with lambda * lam_amp."""
    out, watch, opts = run(3, lam=0.01, lam_min=0.01, maxiter=60)
    rejected = [k for k, d in enumerate(watch.decisions) if d[2] == "reject"]
    assert rejected, "no trial was rejected"
    for k in rejected:
        m, lam, _, value = watch.decisions[k]
        nxt = watch.trials[k + 1]
        assert nxt[0] == m and nxt[1] == pytest.approx(lam * opts.lam_amp)  # same iterate, amplified lambda
        R_m = next(it[1] for it in watch.iterates if it[0] == m)
        assert NORMS["rms"](value) >= NORMS["rms"](R_m)  # rejected because ||R|| did not decrease
    # an accepted trial becomes the next iterate, and its residual decreased
    for m, _lam, decision, value in watch.decisions:
        if decision == "accept":
            nxt = next(it for it in watch.iterates if it[0] == m + 1)
            assert np.array_equal(nxt[1], value)
            assert NORMS["rms"](value) < NORMS["rms"](next(it[1] for it in watch.iterates if it[0] == m))
    assert out.status is Status.CONVERGED
    check_counts(out, watch)
    assert out.fevals > out.iterations


def test_acceptance_at_lambda_max():
    """With a low lam_max the amplification reaches it; the trial there is accepted ("cap") and lambda held."""
    out, watch, opts = run(1, lam=0.01, lam_min=0.01, lam_max=0.1, maxiter=30)
    caps = [k for k, d in enumerate(watch.decisions) if d[2] == "cap"]
    assert caps, "lambda_max was never reached"
    for k in caps:
        m, lam, _, value = watch.decisions[k]
        assert lam == opts.lam_max
        nxt_iterate = next(it for it in watch.iterates if it[0] == m + 1)
        assert np.array_equal(nxt_iterate[1], value)  # accepted although ||R|| did not decrease
        if k + 1 < len(watch.trials):
            assert watch.trials[k + 1][1] == opts.lam_max  # no damping after a cap
    # the amplification never exceeds lam_max
    assert max(t[1] for t in watch.trials) == opts.lam_max
    check_counts(out, watch)


def test_termination_ramp_to_lambda_max():
    """The thesis's termination stage: ||R|| stops decreasing, every trial is rejected while lambda is amplified
    decade by decade up to lambda_max, where the trial is accepted; the next iterate then meets step 7."""
    out, watch, opts = run(3, lam=0.01, lam_min=0.01, maxiter=60)
    assert out.status is Status.CONVERGED and "||R(m) - R(m-1)||" in out.message
    last = [d for d in watch.decisions if d[0] == out.iterations - 1]
    assert [d[2] for d in last] == ["reject"] * (len(last) - 1) + ["cap"] and len(last) >= 4
    lams = [d[1] for d in last]
    assert lams[-1] == opts.lam_max
    np.testing.assert_allclose(np.array(lams[1:]) / np.array(lams[:-1]), opts.lam_amp)
    # the stabilisation before it: lambda at lam_min, accepted decreases
    assert [d[2] for d in watch.decisions[:5]] == ["accept"] * 5 and watch.decisions[0][1] == opts.lam_min
    check_counts(out, watch)


# ---------------------------------------------------------------------------
# steps 5, 7 and 11
# ---------------------------------------------------------------------------

def test_step7_tests_accepted_iterates_and_returns_U_m():
    out, watch, opts = run(1, maxiter=200)
    reading = opts.reading()
    assert out.status is Status.CONVERGED and "||R(m) - R(m-1)||" in out.message
    m = out.iterations
    # the returned state is the last accepted iterate U(m), not the trial solved from it
    last_m, R_m, R_prev, _ = watch.iterates[-1]
    assert last_m == m and np.array_equal(out.state.value, R_m)
    assert watch.trials[-1][0] == m and len(watch.decisions) == out.fevals  # the last trial was never evaluated
    # the test that stopped it compares R(m) with R(m-1), both accepted; no earlier iterate passed it
    assert reading.residual(R_m - R_prev) <= opts.tol
    for k, (_, R, prev, _) in enumerate(watch.iterates[1:-1], start=1):
        assert reading.residual(R - prev) > opts.tol, k
    assert out.history[-1].residual == pytest.approx(NORMS["rms"](R_m))
    check_counts(out, watch)


def test_step7_step_test_returns_U_m():
    """A step test (centred max norm of dU) that passes: U(m) is returned, the trial is not evaluated."""
    reading = Reading("rms", False, "max", True, 1e-4)
    out, watch, _ = run(1, reading=reading, maxiter=200)
    assert out.status is Status.CONVERGED and "||U(m+1) - U(m)||" in out.message
    m, lam, step = watch.trials[-1]
    assert m == out.iterations and reading.step(step) <= 1e-4
    assert all(reading.step(s) > 1e-4 for _, _, s in watch.trials[:-1])
    assert np.array_equal(out.state.value, watch.iterates[-1][1])
    check_counts(out, watch)


def test_step5_residual_below_tol():
    out, watch, _ = run(1, reading=Reading(tol=1.0), maxiter=5)
    assert out.status is Status.CONVERGED and out.iterations == 0 and out.fevals == 0
    assert out.message.startswith("||R|| = ")
    assert not watch.trials


def test_max_iterations_status():
    out, watch, _ = run(1, maxiter=3)
    assert out.status is Status.MAX_ITERATIONS and not out.converged and out.iterations == 3
    check_counts(out, watch)


def test_sufficient_decrease_rejects_small_decreases():
    """With ``sufficient_decrease`` a trial must lower ||R|| by more than tol: the stall comes earlier."""
    strict = Reading("rms", False, "rms", False, 1e-5)
    margin = replace(strict, sufficient_decrease=True)
    assert strict.margin() == 0.0 and margin.margin() == 1e-5
    out, watch, _ = run(1, reading=margin, maxiter=200)
    first = next(d for d in watch.decisions if d[2] == "reject")
    R_m = next(it[1] for it in watch.iterates if it[0] == first[0])
    assert NORMS["rms"](R_m) - 1e-5 <= NORMS["rms"](first[3]) < NORMS["rms"](R_m)  # decreased, but too little
    check_counts(out, watch)


# ---------------------------------------------------------------------------
# readings, presets and options
# ---------------------------------------------------------------------------

def test_norms_and_centring():
    x = np.array([[1.0, -3.0], [2.0, 4.0]])
    assert NORMS["2"](x) == pytest.approx(np.sqrt(30))
    assert NORMS["rms"](x) == pytest.approx(np.sqrt(30 / 4))
    assert NORMS["max"](x) == 4.0
    c = np.full((3, 3), 2.5)  # a constant: zero once its mean is removed
    assert Reading(centre_residual=True).residual(c) == 0.0 and Reading().residual(c) == 2.5
    assert Reading(centre_step=True, step_norm="max").step(c + np.eye(3)) == pytest.approx(2 / 3)


def test_presets():
    assert set(STOPPING) == {"tight", "thesis"}
    tight = make_options("thesis", {})
    assert tight.stopping == "tight" and tight.tol == STOPPING["tight"].tol == 1e-8
    assert tight.reading() == STOPPING["tight"]
    thesis = make_options("thesis", {"stopping": "thesis"})
    assert thesis.tol == STOPPING["thesis"].tol and thesis.reading() == STOPPING["thesis"]
    own = make_options("thesis", {"stopping": "thesis", "tol": 1e-6})
    assert own.reading() == replace(STOPPING["thesis"], tol=1e-6)
    with pytest.raises(mkgrid.InputError, match="option stopping must be one of tight, thesis, got 'loose'"):
        make_options("thesis", {"stopping": "loose"})
    with pytest.raises(mkgrid.InputError, match="unknown option stopping for method 'newton'"):
        make_options("newton", {"stopping": "thesis"})


def test_solve_uses_the_examples_lambda():
    """solve(K, method="thesis") takes Example K's lambda parameters (Table 4.3: lam_min = 10) unless overridden."""
    r = mkgrid.solve(3, n=8, method="thesis", maxiter=2)
    assert r.options.lam_min == 10.0 == example(3).thesis_options["lam_min"]
    assert [rec.lam for rec in r.history[:-1]] == [1e3, 1e2]
    assert mkgrid.solve(3, n=8, method="thesis", maxiter=1, lam_min=100.0).options.lam_min == 100.0
    assert mkgrid.solve("1 + x", n=8, method="thesis", maxiter=1).options.lam_min == 100.0  # not an example
    assert mkgrid.solve(1, n=8, method="thesis", maxiter=1).options.lam_min == 100.0


def test_solve_with_the_thesis_preset():
    r = mkgrid.solve(1, n=10, method="thesis", stopping="thesis")
    assert r.converged and r.status == "converged" and r.options.stopping == "thesis"
    assert r.options.tol == STOPPING["thesis"].tol
    assert r.function_evaluations >= r.iterations == len(r.history) - 1
    tight = mkgrid.solve(1, n=10, method="thesis")
    assert tight.iterations > r.iterations  # the tight default runs on to the discrete solution


def test_cli_solve_example_lambda_and_stopping(tmp_path, capsys):
    out = tmp_path / "o"
    code = cli.main(["solve", "--example", "3", "--n", "8", "--method", "thesis", "--stopping", "thesis",
                     "--no-plots", "--quiet", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert report["options"]["lam_min"] == 10.0 and report["options"]["stopping"] == "thesis"
    code = cli.main(["solve", "--example", "3", "--n", "8", "--stopping", "thesis", "--quiet", "--out", str(out)])
    assert code == 1 and "unknown option stopping for method 'newton'" in capsys.readouterr().err


def test_reproduce_writes_the_history_picture(tmp_path, capsys):
    md = tmp_path / "t.md"
    code = cli.main(["reproduce", "--example", "1", "--n-values", "8", "10", "--method", "thesis",
                     "--stopping", "thesis", "--markdown", str(md)])
    assert code == 0, capsys.readouterr().err
    picture = tmp_path / "t-history.png"
    assert picture.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = md.read_text()
    assert text.startswith("Example 1 (thesis Table 4.1), method thesis, stopping thesis: thesis | ours")
    assert "| 10 x 10 | 1.15e-01 |" in text


def test_plot_convergence():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mkgrid import plot

    out, _, _ = run(3, lam=0.01, lam_min=0.01, maxiter=60)
    fig, axes = plt.subplots(1, 3)
    got = plot.plot_convergence(out.history, axes=axes, label="N = 8")
    assert list(got) == list(axes)
    h = out.history
    np.testing.assert_allclose(axes[0].lines[0].get_ydata(), np.log10([r.step for r in h]))
    np.testing.assert_allclose(axes[1].lines[0].get_ydata(), np.log10([r.residual for r in h]))
    np.testing.assert_allclose(axes[2].lines[0].get_ydata(), np.log10([r.lam for r in h]))
    marked = axes[2].lines[1].get_xdata()  # iterations with rejected trials
    jumps = np.diff([0] + [r.function_evaluations for r in h]) > 1
    np.testing.assert_array_equal(marked, np.array([r.iteration for r in h])[jumps])
    assert len(marked) >= 1
    plt.close(fig)


def test_solve_pictures_of_a_thesis_run(tmp_path):
    """``mkgrid solve --method thesis`` writes history.png with the lambda panel (plot_convergence)."""
    from mkgrid.plot import save_figures

    r = mkgrid.solve(3, n=8, method="thesis", stopping="thesis")
    paths = save_figures(r, tmp_path)
    assert [p.name for p in paths] == ["density.png", "grid.png", "history.png"]
    assert (tmp_path / "history.png").read_bytes()[:4] == b"\x89PNG"
