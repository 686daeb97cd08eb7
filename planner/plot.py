"""Figure of a throw plan like the seed's Fig. 5: states, inputs and F_N against time."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from planner.plan import Plan  # noqa: E402


def _lag_commands(t, u, taus) -> tuple[np.ndarray, np.ndarray]:
    """Per interval c = u + tau du/dt from its start to its end (NaN between, for plot)."""
    slope = np.diff(u, axis=0) / np.diff(t)[:, None]
    c0, c1 = u[:-1] + np.asarray(taus) * slope, u[1:] + np.asarray(taus) * slope
    n = len(t) - 1
    tt = np.column_stack([t[:-1], t[1:], np.full(n, np.nan)]).ravel()
    c = np.stack([c0, c1, np.full_like(c0, np.nan)], axis=1).reshape(3 * n, 2)
    return tt, c


def plot_plan(plan: Plan, path: Path | str, flight=None) -> Path:
    """Write the figure of ``plan`` to ``path`` (PNG/PDF/SVG by suffix).

    ``flight`` (a :class:`planner.flight.FlightPrediction`) adds the pole's
    path after release to the trajectory panel.
    """
    t, s, u = plan.t, plan.state, plan.input
    b = plan.params.get("bounds", {})
    fig, ax = plt.subplots(3, 3, figsize=(13, 9), constrained_layout=True)
    fig.suptitle(
        f"Throw plan, T = {plan.T:g} s, {len(t) - 1} intervals, cost {plan.solver['cost']:.3f}"
    )
    panels = [
        (ax[0, 0], [(s[:, 0], "$x_q$"), (s[:, 1], "$z_q$")], "position (m)"),
        (ax[0, 1], [(s[:, 2], r"$\dot x_q$"), (s[:, 3], r"$\dot z_q$")], "velocity (m/s)"),
        (ax[0, 2], [(s[:, 4], r"$\theta$"), (s[:, 5], r"$\alpha$")], "angle (rad)"),
        (ax[1, 0], [(s[:, 6], r"$\dot\alpha$")], "pole rate (rad/s)"),
        (ax[1, 1], [(u[:, 0], "$a_q$")], "thrust $a_q$ (m/s$^2$)"),
        (ax[1, 2], [(u[:, 1], r"$\Omega_{q,y}$")], "body rate (rad/s)"),
        (ax[2, 0], [(plan.F_N_per_mass, "$F_N / m_p$")], "normal force / $m_p$ (m/s$^2$)"),
    ]
    for a, lines, ylabel in panels:
        for y, label in lines:
            a.plot(t, y, label=label)
        a.set_xlabel("t (s)")
        a.set_ylabel(ylabel)
        a.grid(True, alpha=0.3)
        a.legend(loc="best", fontsize=8)
    if b:
        for y in (b.get("a_q_min"), b.get("a_q_max")):
            if y is not None:
                ax[1, 1].axhline(y, color="k", ls="--", lw=0.8)
        w = b.get("omega_max")
        if w is not None:
            for y in (-w, w):
                ax[1, 2].axhline(y, color="k", ls="--", lw=0.8)
    lag = plan.params.get("input_lag")
    if lag:  # what the vehicle is commanded so that its lagged inputs fly the plan
        tt, c = _lag_commands(t, u, (lag["thrust_tau"], lag["rate_tau"]))
        for i, a in ((0, ax[1, 1]), (1, ax[1, 2])):
            a.plot(tt, c[:, i], "C3:", lw=1.0, label="command (lag)")
            a.legend(loc="best", fontsize=8)
    ax[2, 0].axhline(0.0, color="k", lw=0.8)
    s_T = plan.params.get("s_T")
    if s_T:
        ax[0, 0].plot([plan.T, plan.T], s_T[:2], "kx", label="$s_T$")
        ax[0, 2].plot([plan.T, plan.T], s_T[4:6], "kx")

    # Trajectory in the xz-plane with the pole drawn every few nodes.
    a = ax[2, 1]
    L = plan.L
    a.plot(s[:, 0], s[:, 1], "C0", label="vehicle")
    for k in np.linspace(0, len(t) - 1, 11).astype(int):
        x, z, th, al = s[k, 0], s[k, 1], s[k, 4], s[k, 5]
        a.plot([x, x + 2 * L * np.sin(al)], [z, z + 2 * L * np.cos(al)], "C1", lw=1.5)
        a.plot([x - 0.15 * np.cos(th), x + 0.15 * np.cos(th)],
               [z + 0.15 * np.sin(th), z - 0.15 * np.sin(th)], "k", lw=2)  # fmt: skip
    if flight is not None:
        st = flight.states
        a.plot(st[:, 0], st[:, 2], "C2--", label="pole centre after release")
    a.set_aspect("equal", adjustable="datalim")
    a.set_xlabel("x (m)")
    a.set_ylabel("z (m)")
    a.grid(True, alpha=0.3)
    a.legend(loc="best", fontsize=8)

    a = ax[2, 2]
    a.axis("off")
    v = plan.verification
    lines = [
        f"solver: {plan.solver['status']}, {plan.solver['iterations']} iterations, "
        f"{1e3 * plan.solver['solve_time_s']:.0f} ms",
        f"min F_N/m_p: {plan.F_N_per_mass[:-1].min():.3f} m/s^2, at T {plan.F_N_per_mass[-1]:.4f}",
        f"L = {L:g} m",
    ]
    if v:
        lines.append(
            f"re-integration error at T: {1e3 * v['final_error_pos_m']:.3f} mm, "
            f"{1e3 * v['final_error_ang_rad']:.3f} mrad"
        )
    if flight is not None and flight.landing_time is not None:
        lines.append(
            f"pole apex {flight.apex_position[2]:.2f} m at +{flight.apex_time:.2f} s, "
            f"lands x = {flight.landing_position[0]:.2f} m at +{flight.landing_time:.2f} s"
        )
    a.text(0.0, 1.0, "\n".join(lines), va="top", family="monospace", fontsize=8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
