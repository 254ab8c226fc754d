"""``osp-pyro fit``: a thin wrapper around the fit routes.

``cmd_fit(args)`` loads ``--data`` (default: the 10 Hz DUT copy), fits (``inference.fit.routes.fit_route``:
Pyro SVI-MAP by default (``inference.fit.DEFAULT_FIT_METHOD``), ``--method block-descent`` the paper's, then the
``--scale-classes`` step, then by default the place level's population: ``--places``), writes the parameters as JSON
(``OSPParams.to_json``: top-level ``u``, ``beta``, ``sigma_v``, ..., provenance in ``extra``) and prints a summary.
"""
from __future__ import annotations

import time
from pathlib import Path

from inference.cli.config import FitArgs

DEFAULT_RESTARTS = FitArgs.restarts      # the CLI's one default, also bench fit's


def format_summary(result, path=None, fmt=None) -> str:
    """The human-readable report of a block-descent fit."""
    p, c, t = result.params, result.counts, result.timings
    lines = []
    if path is not None:
        lines.append(f"data: {path} (format {fmt}), {c['clips']} clip(s)")
    lines.append(f"pedestrians: {c['pedestrians_total']} total, {c['pedestrians_used']} used, "
                 f"{c['pedestrians_excluded']} excluded")
    for reason, n in c["excluded_by_reason"].items():
        if n:
            lines.append(f"  excluded {n:5d}: {reason}")
    if c["excluded_no_free_step"]:
        lines.append(f"    (no interaction-free step: {', '.join(c['excluded_no_free_step'])})")
    lines.append(f"frames (steps): {c['frames_total']} used, {c['frames_in_Q']} interaction-free (Q), "
                 f"{c['frames_not_in_Q']} with one candidate vehicle, {c['frames_yielding']} fitted as yielding; "
                 f"{c['pedestrians_with_interaction']} pedestrians with a candidate vehicle")
    d = result.diagnostics
    lines.append(f"sigma_v = {p.sigma_v:.5f} m/s per step (ML, +- {d['sigma_v_std_error']:.5f}; "
                 f"sigma_x = {p.sigma_x} m fixed; smoother: {d['smoother']})")
    lines.append("u (f_u at |x_perp| = " + ", ".join(f"{k:g}" for k in range(p.n_u)) + " m):")
    lines.append("   " + " ".join(f"{x:6.3f}" for x in p.u) +
                 f"   (active at -1: {d['u_active_lower']}, at +1: {d['u_active_upper']}; "
                 f"KKT residual {d['u_kkt_residual']:.1e})")
    n_b = p.n_b
    nodes = [p.grid_lo + k * (p.grid_hi - p.grid_lo) / (n_b - 1) for k in range(n_b)]
    lines.append(f"beta: bias {p.beta[0]:.3f}; grid (rows log10 d, columns log10 tau = "
                 + ", ".join(f"{x:g}" for x in nodes) + "), beta . z = logit P(continue):")
    for i in range(n_b):
        row = p.beta[1 + i * n_b: 1 + (i + 1) * n_b]
        lines.append(f"   {nodes[i]:4.1f} | " + " ".join(f"{x:8.3f}" for x in row))
    lines.append(f"objective l_c = {d.get('objective', result.objective_history[-1]):.4f} "
                 f"({d['estimator']}; {result.n_iter} iterations, converged: {result.converged}); restarts: "
                 + ", ".join(f"{r['objective']:.2f}" for r in result.restarts))
    lines.append("seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in t.items()))
    return "\n".join(lines)


def cmd_fit(args) -> None:
    from inference.cli.args import check_output, load_table
    from inference.fit import TRANSIENTS
    from inference.fit.routes import fit_route
    from inference.util.atomic import atomic_path
    method = args.method                                  # args: inference.cli.config.FitArgs (every default there)
    out = check_output(Path(args.out), "json:sigma_v", inputs=[args.data])   # replaces only an earlier params file
    t0 = time.perf_counter()
    path, fmt, table = load_table(args)
    t_load = time.perf_counter() - t0
    kwargs = {"restarts": args.restarts} if method == "block-descent" else {}
    rf = fit_route(table, method, clips=args.clips, seed=args.seed, use_all=args.use_all, progress=True,
                   scale_classes=args.scale_classes, places=args.places, transient=TRANSIENTS[args.transient],
                   free_steps=args.free_steps, preferred_speed=args.preferred_speed, yield_form=args.yield_form,
                   inline_prior=args.inline_prior, transient_axes=args.transient_axes,
                   transient_free_decay=args.transient_free_decay, adapt_clip_spread=args.adapt_clip_spread,
                   adapt_ahead_rule=args.adapt_ahead_rule, ahead_rule=args.ahead_rule, **kwargs)
    params = rf.params.replace(extra={**rf.params.extra, "data": {**rf.params.extra.get("data", {}),
                                                                   "path": str(path), "format": fmt},
                                      "load_seconds": round(t_load, 3)})
    with atomic_path(out) as tmp:
        params.to_json(tmp)
    if method == "block-descent":
        print(format_summary(rf.result, path, fmt))
    else:
        rec = rf.result.record
        print(f"pedestrians: {rf.pedestrians_total} total, {rf.pedestrians_used} used"
              f"{' (use_all: with several candidate vehicles too)' if rf.use_all else ''}; "
              f"{rec['counts']['frames_in_segments']} steps with a candidate; {rec['epochs']} epochs, "
              f"{rec['seconds']:.1f} s")
        print(f"sigma_v = {params.sigma_v:.5f}\nu = {[round(x, 4) for x in params.u]}\n"
              f"beta = {[round(x, 4) for x in params.beta]}")
    if params.n_scales > 1:
        print(f"scale classes: observed-window s = {[round(x, 3) for x in params.velocity_scales]}, free-step "
              f"f = {[round(x, 3) for x in params.free_scales]} (x sigma_v), pi = "
              f"{[round(x, 3) for x in params.scale_probs]}"
              + (f", pi with a vehicle ahead = {[round(x, 3) for x in params.ahead_scale_probs]}"
                 if params.ahead_scale_probs else "") + f", sigma_x = {params.sigma_x:.4f} m")
    if params.has_transient:
        scales, rhos = params.transients
        print(f"transients: sd {[round(x, 4) for x in scales]} m/s per step, decay {[round(x, 3) for x in rhos]} "
              "per step (one per class)")
    if params.heading_transient:
        print(f"transient axes: sd x {[round(x, 3) for x in params.transient_along]} along the observed heading, "
              "/ the same across it (one per class)")
    if params.free_transient_decay:
        print(f"transient decay on the predicted steps: {[round(x, 3) for x in params.class_transient_free_rhos]} per "
              "step (one per class)")
    if params.damped:
        print(f"damped free steps: rho = {params.free_rho:.4f} per step")
    if params.preferred_speed:
        print(f"preferred speed: {params.preferred_speed:.3f} m/s, the gap decaying by {params.preferred_rho:.3f} per "
              "step")
    if params.population:
        rec = params.extra.get("population_fit", {})
        print(f"place level: a population over the sites {sorted(params.population['places'])} and "
              f"{rec.get('clips', '?')} clips (what `osp-pyro adapt` and a place it never saw use; --no-places: "
              f"without); vehicle-ahead rule {params.ahead_rule!r}")
    elif args.places:
        why = params.extra.get("population_fit", {}).get("skipped") or "it acts on the scale classes (J = 1 has none)"
        print(f"no place level: {why}; osp-pyro adapt will refuse this file")
    print(f"wrote {out} ({time.perf_counter() - t0:.1f} s)")

