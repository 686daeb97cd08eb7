"""The PNG plots of a run (matplotlib, Agg backend, no display needed).

Each plot function draws what the logs hold and returns a status: "ok", or
"not in log: ..." — then the PNG still exists and says so, so a report never
has a broken image. Time axes are seconds since the throw began (else since
the first message), on the run log's clock.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import os
import sys
import threading
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from flightstack.analysis.summary import (  # noqa: E402
    Analysis,
    estimate_vs_truth,
    nis_data,
    phase_segments,
)
from flightstack.analysis.throw import (  # noqa: E402
    STATE_NAMES,
    along,
    alpha_dot_of,
    alpha_of_axis,
    theta_of_quaternions,
)

_log = logging.getLogger(__name__)

DPI = 110
LABELS = {
    "x_q": "x_q [m]",
    "z_q": "z_q [m]",
    "vx_q": "vx_q [m/s]",
    "vz_q": "vz_q [m/s]",
    "theta": "θ [rad]",
    "alpha": "α [rad]",
    "alpha_dot": "α̇ [rad/s]",
}


def _placeholder(path: Path, title: str, note: str) -> str:
    fig, ax = plt.subplots(figsize=(6, 2.5))
    ax.axis("off")
    ax.set_title(title)
    ax.text(0.5, 0.5, note, ha="center", va="center", fontsize=12, transform=ax.transAxes)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return note


def _save(fig: plt.Figure, path: Path) -> str:
    fig.tight_layout()
    # tight_layout leaves a placeholder layout engine, for which savefig draws the whole
    # figure once without rendering before the real draw; the layout is done, so drop
    # the engine: the same pixels, a third less time per plot.
    fig.set_layout_engine(None)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return "ok"


def _mark_release(ax: plt.Axes, a: Analysis) -> None:
    r = a.throw
    if r.t_release is not None:
        ax.axvline(a.truth_t_to_run(r.t_release) - a.t0, color="k", ls=":", lw=1, label="release")


def plot_plan_vs_flown(a: Analysis, path: Path) -> str:
    """Plan against flown: x, z, θ, α, α̇ over the throw (truth, and estimate)."""
    title = "Throw: plan vs flown"
    veh, pole = a.truth_topic("/truth/vehicle"), a.truth_topic("/truth/pole")
    if a.plan is None and veh is None:
        return _placeholder(path, title, "not in log: plan.json, /truth/vehicle")
    names = ("x_q", "z_q", "theta", "alpha", "alpha_dot")
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 10), sharex=True)
    T = a.plan.T if a.plan is not None else 2.5
    span = (-0.5, T + 1.0)
    if a.plan is not None:
        tp = np.linspace(0.0, T, 300)
        sp = a.plan.states_at(tp)
        for ax, n in zip(axes, names, strict=True):
            ax.plot(tp, sp[:, STATE_NAMES.index(n)], "--", color="tab:blue", label="plan")
    if veh is not None and pole is not None and a.throw.t_throw_start is not None:
        t_start = a.throw.t_throw_start
        m = (veh.t >= t_start + span[0]) & (veh.t <= t_start + span[1])
        origin = veh.interp("p", t_start)
        h = a.throw.heading_rad  # the plan's x: along the throw's heading
        flown = {
            "x_q": along(veh["p"][m], h) - along(origin, h),
            "z_q": veh["p"][m, 2] - origin[2],
            "theta": theta_of_quaternions(veh["q"][m], h),
        }
        mp = (pole.t >= t_start + span[0]) & (pole.t <= t_start + span[1])
        flown_pole = {
            "alpha": alpha_of_axis(pole["n"][mp], h),
            "alpha_dot": alpha_dot_of(pole["n"][mp], pole["omega"][mp], h),
        }
        for ax, n in zip(axes, names, strict=True):
            if n in flown:
                ax.plot(veh.t[m] - t_start, flown[n], color="tab:orange", label="flown (truth)")
            else:
                ax.plot(
                    pole.t[mp] - t_start, flown_pole[n], color="tab:orange", label="flown (truth)"
                )
    else:
        axes[0].text(0.5, 0.5, "truth not in log", transform=axes[0].transAxes, ha="center")
    ctl = a.run.get("/control/throw")
    if ctl is not None and ctl.n and "t_rel" in ctl and np.ndim(ctl["flown"]) == 2:
        for ax, n in zip(axes, names, strict=True):
            i = STATE_NAMES.index(n)
            if i < ctl["flown"].shape[1]:
                ax.plot(
                    ctl["t_rel"],
                    ctl["flown"][:, i],
                    ":",
                    color="tab:green",
                    lw=1.2,
                    label="flown (controller's estimate)",
                )
    for ax, n in zip(axes, names, strict=True):
        ax.set_ylabel(LABELS[n])
        ax.grid(alpha=0.3)
        _mark_release(ax, a)
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title(title + ("" if a.throw.success else "  (criterion not met)"))
    axes[-1].set_xlabel("time since throw start [s]")
    axes[-1].set_xlim(*span)
    return _save(fig, path)


def plot_setpoints(a: Analysis, path: Path) -> str:
    """Setpoint body rates and thrust against the vehicle's (truth)."""
    title = "Setpoints vs vehicle"
    sp = a.run.get("/setpoint")
    if sp is None:
        return _placeholder(path, title, "not in log: /setpoint")
    veh = a.truth_topic("/truth/vehicle")
    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    t = sp.t - a.t0
    omega = sp["omega_sent"] if "omega_sent" in sp else sp["omega"] if "omega" in sp else None
    for i, axis in enumerate("xyz"):
        ax = axes[i]
        if omega is not None:
            ax.plot(t, omega[:, i], lw=1, label=f"setpoint Ω_{axis}")
        if veh is not None:
            ax.plot(
                a.truth_t_to_run(veh.t) - a.t0,
                veh["omega"][:, i],
                lw=1,
                alpha=0.8,
                label=f"vehicle Ω_{axis} (truth)",
            )
        ax.set_ylabel(f"Ω_{axis} [rad/s]")
        ax.legend(loc="upper left", fontsize=7)
        ax.grid(alpha=0.3)
    ax = axes[3]
    a_q = sp["a_q_sent"] if "a_q_sent" in sp else sp["a_q"] if "a_q" in sp else None
    if a_q is not None:
        ax.plot(t, a_q, lw=1, label="setpoint a_q")
    if veh is not None and veh.n > 2:
        # The vehicle's mass-normalised thrust: |dv/dt + g e_z| from truth.
        acc = np.gradient(veh["v"], veh.t, axis=0)
        acc[:, 2] += 9.81
        ax.plot(
            a.truth_t_to_run(veh.t) - a.t0,
            np.linalg.norm(acc, axis=1),
            lw=1,
            alpha=0.8,
            label="vehicle |a + g| (truth)",
        )
    ax.set_ylabel("a_q [m/s²]")
    ax.set_xlabel("time since throw start [s]" if a.t_throw is not None else "time [s]")
    ax.legend(loc="upper left", fontsize=7)
    ax.grid(alpha=0.3)
    for ax in axes:
        _mark_release(ax, a)
        _shade_phases(ax, a)
    axes[0].set_title(title + " (background: phase)")
    return _save(fig, path)


PHASE_COLORS = {
    "throw": "tab:orange",
    "balance": "tab:green",
    "recover": "tab:purple",
    "abort": "tab:red",
    "land": "tab:gray",
}


def _shade_phases(ax: plt.Axes, a: Analysis) -> None:
    """Background colour per /setpoint phase, labelled once at the top."""
    sp = a.run.get("/setpoint")
    if sp is None or "phase" not in sp:
        return
    for name, t0, t1, _ in phase_segments(sp):
        color = PHASE_COLORS.get(name.lower())
        if color is not None:
            ax.axvspan(t0 - a.t0, t1 - a.t0, color=color, alpha=0.07, lw=0)


def plot_normal_force(a: Analysis, path: Path) -> str:
    """F_N from truth (and the plan's F_N = m_p F_N_per_mass)."""
    title = "Normal force F_N (63)"
    contact = a.truth_topic("/truth/contact")
    if contact is None or "F_N" not in contact:
        return _placeholder(path, title, "not in log: /truth/contact (F_N)")
    fig, ax = plt.subplots(figsize=(8, 3.5))
    t = a.truth_t_to_run(contact.t) - a.t0
    ax.plot(t, contact["F_N"], lw=1, label="F_N (truth)")
    if "attached" in contact:
        attached = contact["attached"].astype(bool)
        ax.fill_between(
            t,
            0,
            1,
            where=attached,
            transform=ax.get_xaxis_transform(),
            color="tab:green",
            alpha=0.08,
            label="attached",
        )
    if a.plan is not None and "m_p" in a.plan.params:
        ax.plot(a.plan.t, a.plan.F_N_per_mass * float(a.plan.params["m_p"]), "--", label="plan")
    ax.axhline(0, color="k", lw=0.5)
    _mark_release(ax, a)
    ax.set_xlabel("time since throw start [s]" if a.t_throw is not None else "time [s]")
    ax.set_ylabel("F_N [N]")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def _window(a: Analysis, t: np.ndarray) -> np.ndarray:
    """Mask of the interesting span: 1 s before the throw to 1.5 s after the release."""
    if a.t_throw is None:
        return np.ones(len(t), dtype=bool)
    end = a.t_throw + (a.plan.T if a.plan is not None else 2.5) + 1.5
    if a.throw.t_release is not None:
        end = a.truth_t_to_run(a.throw.t_release) + 1.5
    return (t >= a.t_throw - 1.0) & (t <= end)


def plot_estimate(a: Analysis, path: Path) -> str:
    """Pole estimate against truth: values (left) and error with ±2σ (right)."""
    title = "Pole estimate vs truth"
    if a.run.get("/estimate/pole") is None:
        return _placeholder(path, title, "not in log: /estimate/pole")
    ev = estimate_vs_truth(a)
    if ev is None or "p" not in ev:
        return _placeholder(path, title, "not in log: /truth/pole or estimate p")
    m = _window(a, ev["t"])
    t = ev["t"][m] - a.t0
    est, tru = ev["p"][0][m], ev["p"][1][m]
    sigma = ev["sigma_p"][m] if "sigma_p" in ev else None
    fig, axes = plt.subplots(4, 2, figsize=(11, 9), sharex=True)
    for i, axis in enumerate("xyz"):
        ax, ax_e = axes[i]
        ax.plot(t, tru[:, i], color="k", lw=1, label="truth")
        ax.plot(t, est[:, i], color="tab:red", lw=1, ls="--", label="estimate")
        ax.set_ylabel(f"pole p_{axis} [m]")
        err = (est[:, i] - tru[:, i]) * 1e3
        ax_e.plot(t, err, color="tab:red", lw=1, label="estimate - truth")
        if sigma is not None:
            s2 = 2e3 * sigma[:, i]
            ax_e.fill_between(t, -s2, s2, color="tab:blue", alpha=0.2, label="±2σ (estimator)")
        ax_e.set_ylabel(f"error p_{axis} [mm]")
        finite = np.abs(err[np.isfinite(err)])
        if finite.size:  # a reset spike must not flatten the plot
            lim = max(3 * float(np.percentile(finite, 95)), 1.0)
            ax_e.set_ylim(-lim, lim)
    ax, ax_e = axes[3]
    if "n" in ev:
        a_t, a_e = alpha_of_axis(ev["n"][1][m]), alpha_of_axis(ev["n"][0][m])
        ax.plot(t, a_t, color="k", lw=1, label="truth")
        ax.plot(t, a_e, color="tab:red", lw=1, ls="--", label="estimate")
        ax_e.plot(t, np.degrees(np.angle(np.exp(1j * (a_e - a_t)))), color="tab:red", lw=1)
    else:
        ax.text(0.5, 0.5, "n not in log", transform=ax.transAxes, ha="center")
    ax.set_ylabel("α [rad]")
    ax_e.set_ylabel("error α [deg]")
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
        _mark_release(ax, a)
    axes[0, 0].legend(loc="best", fontsize=7)
    axes[0, 1].legend(loc="best", fontsize=7)
    axes[0, 0].set_title(title)
    axes[0, 1].set_title("error with the estimator's ±2σ")
    xlabel = "time since throw start [s]" if a.t_throw is not None else "time [s]"
    axes[3, 0].set_xlabel(xlabel)
    axes[3, 1].set_xlabel(xlabel)
    return _save(fig, path)


def plot_nis(a: Analysis, path: Path) -> str:
    """NIS of the pole estimator with its chi-square gate."""
    title = "Pole estimator NIS"
    data = nis_data(a)
    if data is None:
        return _placeholder(path, title, "not in log: /estimate/pole (nis)")
    t, nis, gate, dof = data
    fig, ax = plt.subplots(figsize=(8, 3.5))
    est = a.run.topics["/estimate/pole"]
    modes = est["mode"].astype(str) if "mode" in est else np.full(len(t), "NIS")
    for mode in sorted(set(modes)):
        m = modes == mode
        ax.semilogy(t[m] - a.t0, np.clip(nis[m], 1e-3, None), ".", ms=2, label=mode)
    ax.axhline(gate, color="tab:red", label=f"gate {gate:.1f}")
    ax.axhline(dof, color="tab:green", ls="--", label=f"expected {dof}")
    _mark_release(ax, a)
    ax.set_xlabel("time since throw start [s]" if a.t_throw is not None else "time [s]")
    ax.set_ylabel("NIS")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3, which="both")
    return _save(fig, path)


def plot_timing(a: Analysis, path: Path) -> str:
    """Setpoint period, mocap capture intervals and loop compute time histograms."""
    title = "Timing"
    sp = a.run.get("/setpoint")
    mocap = {k: v for k, v in a.run.matching("/mocap/").items() if v.n > 1}
    loop = a.run.get("/timing/loop")
    if (sp is None or sp.n < 2) and not mocap and loop is None:
        return _placeholder(path, title, "not in log: /setpoint, /mocap/*, /timing/loop")
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
    ax = axes[0]
    if sp is not None and sp.n > 1:
        _hist(ax, np.diff(sp.t) * 1e3, color="tab:blue")
        ax.set_yscale("log")
        ax.set_title(f"setpoint period ({a.run.clock} clock)")
    else:
        ax.text(0.5, 0.5, "not in log: /setpoint", transform=ax.transAxes, ha="center")
    ax.set_xlabel("period [ms]")
    ax = axes[1]
    for i, (topic, d) in enumerate(sorted(mocap.items())):
        tc = np.asarray(d["t_capture"], float) if "t_capture" in d else d.t
        _hist(ax, np.diff(tc) * 1e3, color=f"C{i}", alpha=0.5, label=topic)
    if mocap:
        ax.set_yscale("log")
        ax.legend(fontsize=7)
        ax.set_title("mocap capture interval (gaps = drops)")
    else:
        ax.text(0.5, 0.5, "not in log: /mocap/*", transform=ax.transAxes, ha="center")
    ax.set_xlabel("interval [ms]")
    ax = axes[2]
    if loop is not None and "compute_ms" in loop and loop.n:
        _hist(ax, np.asarray(loop["compute_ms"], float), color="tab:green", label="tick compute")
        f2s = np.asarray(loop.get("frame_to_setpoint_ms", []), dtype=float)
        if np.isfinite(f2s).any():
            _hist(
                ax,
                f2s[np.isfinite(f2s)],
                color="tab:purple",
                alpha=0.5,
                label="mocap frame -> setpoint",
            )
        ax.set_yscale("log")
        ax.legend(fontsize=7)
        ax.set_title("loop (wall clock)")
    else:
        ax.text(0.5, 0.5, "not in log: /timing/loop", transform=ax.transAxes, ha="center")
    ax.set_xlabel("time [ms]")
    return _save(fig, path)


def _hist(ax: plt.Axes, values: np.ndarray, **style: object) -> None:
    """``ax.hist(values, bins=60, **style)`` drawn as one filled step patch instead of
    60 bar rectangles: the same bins and look, a quarter less time for the timing plot.
    The bins are hist's: 60 over the range of the finite (non-NaN) values, widened to at
    least 1 % of their size (lockstep's periods are one value give or take rounding, which
    would put the axis in offset notation: "1e-12 + 5")."""
    x = np.asarray(values, dtype=float)
    lo, hi = (np.nanmin(x), np.nanmax(x)) if x.size else (np.inf, -np.inf)
    if lo <= hi:
        pad = max(0.0, 0.005 * max(abs(lo), abs(hi), 1e-9) - 0.5 * (hi - lo))
        lo, hi = lo - pad, hi + pad
    counts, edges = np.histogram(x, bins=60, range=(lo, hi) if lo <= hi else None)
    ax.stairs(counts, edges, fill=True, **style)
    ax.ticklabel_format(axis="x", useOffset=False)


def plot_xz_path(a: Analysis, path: Path) -> str:
    """The xz path of vehicle and pole (truth), the plan, the release."""
    title = "xz path"
    veh, pole = a.truth_topic("/truth/vehicle"), a.truth_topic("/truth/pole")
    est = a.run.get("/estimate/pole")
    if veh is None and est is None:
        return _placeholder(path, title, "not in log: /truth/vehicle, /estimate/pole")
    fig, ax = plt.subplots(figsize=(7, 6))
    h = a.throw.heading_rad  # horizontal: along the throw's heading (x at 0)
    if veh is not None:
        ax.plot(along(veh["p"], h), veh["p"][:, 2], c="tab:blue", lw=1, label="vehicle (truth)")
    if pole is not None:
        ax.plot(
            along(pole["p"], h), pole["p"][:, 2], color="tab:orange", lw=1, label="pole (truth)"
        )
    if est is not None and "p" in est and np.ndim(est["p"]) == 2:
        ax.plot(
            along(est["p"], h), est["p"][:, 2], ":", color="tab:red", lw=1, label="pole estimate"
        )
    if a.plan is not None and a.throw.origin_xz is not None:
        ox, oz = a.throw.origin_xz
        ax.plot(
            a.plan.state[:, 0] + ox,
            a.plan.state[:, 1] + oz,
            "--",
            color="k",
            lw=1,
            label="plan (vehicle)",
        )
    r = a.throw
    if r.t_release is not None and veh is not None:
        pv = veh.interp("p", r.t_release)
        ax.plot(along(pv, h), pv[2], "k*", ms=12, label="release")
        if pole is not None:
            pp = pole.interp("p", r.t_release)
            ax.plot(along(pp, h), pp[2], "r*", ms=12)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]" if h == 0.0 else f"along the throw, {math.degrees(h):g} deg from x [m]")
    ax.set_ylabel("z [m]")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_prediction(a: Analysis, path: Path) -> str:
    """The catch point predicted from each free-flight estimate, against the crossing."""
    title = "Catch-point prediction against the crossing"
    sec = a.prediction
    pred = sec.get("predictions")
    if not sec.get("available") or not pred or not pred["n"]:
        return _placeholder(path, title, sec.get("note", "no prediction before the crossing"))
    lead = np.asarray(pred["lead_s"])
    fig, (ax_p, ax_t) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    ax_p.plot(lead, 100 * np.asarray(pred["position_error_m"]), ".-", ms=3, label="estimate")
    ax_t.plot(lead, pred["time_error_ms"], ".-", ms=3, label="estimate")
    plan = sec.get("plan")
    if plan is not None:
        ax_p.axhline(100 * plan["position_error_m"], color="tab:gray", ls="--", label="plan")
        ax_t.axhline(plan["time_error_ms"], color="tab:gray", ls="--", label="plan")
    ax_t.axhline(0.0, color="k", lw=0.5)
    ax_p.set_ylabel("catch point error [cm]")
    ax_t.set_ylabel("crossing time error [ms]")
    ax_t.set_xlabel(f"lead: time before the crossing [s] ({sec['reference']})")
    ax_t.invert_xaxis()  # time runs left to right
    ax_p.set_title(f"{title} at z = {sec['catch_height_m']:.2f} m")
    for ax in (ax_p, ax_t):
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


PLOTS: dict[str, tuple[str, Callable[[Analysis, Path], str]]] = {
    "plan_vs_flown.png": ("Plan against flown (x, z, θ, α, α̇)", plot_plan_vs_flown),
    "setpoints.png": ("Setpoint rates and thrust against the vehicle's", plot_setpoints),
    "normal_force.png": ("F_N from truth", plot_normal_force),
    "estimate.png": ("Pole estimate against truth (±2σ)", plot_estimate),
    "nis.png": ("NIS with its gate", plot_nis),
    "timing.png": ("Timing: setpoint period, mocap inter-arrival", plot_timing),
    "xz_path.png": ("xz path of vehicle and pole", plot_xz_path),
    "prediction.png": ("Catch-point prediction from the estimates", plot_prediction),
}


def make_plots(a: Analysis, out: Path, workers: int | None = None) -> dict[str, dict[str, str]]:
    """Draw every plot into ``out``; returns {file: {"title", "status"}}.

    ``workers`` processes draw them in parallel (default: one per CPU this process
    may use; 1 = here, serially); the PNGs are the same either way.
    """
    out.mkdir(parents=True, exist_ok=True)
    n = min(len(PLOTS), workers if workers is not None else _usable_cpus())
    statuses = _draw_in_parallel(a, out, n) if n > 1 else {}
    for name, (_, fn) in PLOTS.items():
        if name not in statuses:  # serial, or what the workers did not draw
            statuses[name] = fn(a, out / name)
    return {name: {"title": title, "status": statuses[name]} for name, (title, _) in PLOTS.items()}


def _usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


# Slowest first, so that the pool's greedy order balances the workers (CPU seconds
# on the demo: estimate 0.38, timing 0.34, setpoints and plan_vs_flown 0.24, nis 0.17,
# xz_path and normal_force 0.09).
_COST_ORDER = (
    "estimate.png",
    "timing.png",
    "setpoints.png",
    "plan_vs_flown.png",
    "nis.png",
    "xz_path.png",
    "normal_force.png",
)

_FORK_SAFE = sys.platform.startswith("linux") and "fork" in multiprocessing.get_all_start_methods()

# What forked workers draw from: the parent's analysis, inherited through fork()
# (nothing is pickled but the plot's name and its status).
_FORKED: tuple[Analysis, Path] | None = None


def _draw_forked(name: str) -> tuple[str, str | None]:
    """In a worker: draw one plot; None if it raised (the parent then draws it itself,
    so an error surfaces exactly as in the serial path)."""
    assert _FORKED is not None
    a, out = _FORKED
    try:
        return name, PLOTS[name][1](a, out / name)
    except Exception:
        _log.debug("worker failed on %s; the parent redraws it", name, exc_info=True)
        return name, None
    finally:
        plt.close("all")


def _draw_in_parallel(a: Analysis, out: Path, workers: int) -> dict[str, str]:
    """{name: status} of the plots forked workers drew; what fails is left out.

    Only fork shares the loaded analysis for free (spawn would pickle it and re-import
    everything), and only on Linux is fork safe with the libraries loaded (macOS's
    system frameworks are not fork-safe), so elsewhere this draws nothing and the
    caller goes serial; so it does while other threads run: a lock one of them holds at
    the fork would stay held forever in the child.
    """
    global _FORKED
    if not _FORK_SAFE or threading.active_count() > 1:
        _log.debug("plots drawn serially (no safe fork here, or other threads alive)")
        return {}
    order = [n for n in _COST_ORDER if n in PLOTS] + [n for n in PLOTS if n not in _COST_ORDER]
    statuses: dict[str, str] = {}
    _FORKED = (a, out)
    try:
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
            for name, status in pool.map(_draw_forked, order):
                if status is not None:
                    statuses[name] = status
    except (OSError, BrokenProcessPool) as exc:  # fork refused, a worker killed, ...
        _log.warning("drawing the plots in parallel failed (%s); drawing them here", exc)
    finally:
        _FORKED = None
    return statuses
