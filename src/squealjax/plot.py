"""Figures from loaded result files; no numerics beyond picking what to draw.

:func:`plot_result` looks at what a file holds and draws the matching picture:

- 1-D sweep with eigenvalues: the root locus (upper half-plane, coloured by
  the swept parameter, the crossing marked) — the paper's Fig. 9;
- 1-D sweep with a critical value: the critical value against the axis
  (Figs. 10-12);
- 2-D sweep: a coloured map of the critical value (or growth rate) with the
  stability boundary and, where the sweep asks for them, contour lines such
  as constant braking torque;
- otherwise: each least-stable-eigenvalue output against the axis.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from squealjax.io.hdf5 import SweepResult


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only; never needs a display
    import matplotlib.pyplot as plt

    return plt


def _label(result: SweepResult, name: str) -> str:
    unit = result.units.get(name, "")
    return f"{name} ({unit})" if unit and unit != "-" else name


def _is_log(values: np.ndarray) -> bool:
    v = values[np.isfinite(values)]
    if v.size < 3 or np.any(v <= 0):
        return False
    ratio = v.max() / v.min()
    if ratio < 5:
        return False
    steps = np.diff(np.log(v))
    return bool(np.allclose(steps, steps[0], rtol=1e-6))


def _title(result: SweepResult, fallback: str) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(str(result.attrs.get("title") or fallback), 70))


def _critical_name(result: SweepResult) -> str:
    crit = result.attrs.get("critical") or {}
    return f"{crit.get('over', 'critical')}_crit" if isinstance(crit, dict) else "critical"


def plot_result(result: SweepResult, out: str | os.PathLike, *, dpi: int = 130) -> Path:
    """Draw the figure that fits ``result`` into ``out`` (PNG, PDF, SVG by suffix)."""
    plt = _pyplot()
    axes = list(result.axes)
    fig, ax = plt.subplots(figsize=(7.0, 5.0), constrained_layout=True)
    try:
        if axes and axes[-1] == "sample" and len(axes) in (1, 2):
            _propensity(result, fig, ax)
        elif len(axes) == 1 and "eigenvalues" in result.maps:
            _root_locus(result, fig, ax)
        elif len(axes) == 1:
            _curves(result, ax)
        elif len(axes) == 2:
            _map(result, fig, ax)
        else:
            raise ValueError(f"{result.path}: plotting supports 1-D and 2-D sweeps, this one has axes {axes}")
        if not result.complete:
            fig.text(0.01, 0.01, f"partial file: {result.done.mean():.0%} of points done", color="red", fontsize=8)
        out = Path(out)
        fig.savefig(out, dpi=dpi)
    finally:
        plt.close(fig)
    return out


def branches_of(result: SweepResult):
    """Tracked root-locus branches of a 1-D eigenvalue sweep (points done only)."""
    from squealjax.rootlocus import from_eigenvalues

    (name,) = result.axes
    d = result.done
    return from_eigenvalues(result.maps["eigenvalues"][d], result.axes[name][d], model=result.model, over=name)


def _root_locus(result: SweepResult, fig, ax) -> None:
    (name,) = result.axes
    x = result.axes[name]
    lam = result.maps["eigenvalues"]  # (n_points, 2n)
    done = result.done
    norm = _color_norm(x)
    upper = lam.imag >= 0
    for mode in range(lam.shape[1]):
        sel = done & upper[:, mode]
        sc = ax.scatter(lam[sel, mode].real, lam[sel, mode].imag, c=x[sel], s=6, cmap="viridis", norm=norm)
    fig.colorbar(sc, ax=ax, label=_label(result, name))
    ax.axvline(0.0, color="k", lw=0.8)
    growth = np.max(lam.real, axis=1)
    crossing = np.flatnonzero(done[:-1] & done[1:] & (growth[:-1] <= 0) & (growth[1:] > 0))
    for i in crossing:
        j = int(np.argmax(lam[i + 1].real))
        ax.plot(0.0, abs(lam[i + 1, j].imag), "r*", ms=14,
                label=f"crossing near {name} = {x[i + 1]:.4g} {result.units.get(name, '')}")
    if crossing.size:
        ax.legend(loc="best")
    ax.set_xlabel("Re λ (1/s)")
    ax.set_ylabel("Im λ (1/s)")
    ax.set_title(_title(result, f"root locus over {name}"))
    ax.grid(True, alpha=0.3)


def _color_norm(x: np.ndarray):
    from matplotlib.colors import LogNorm, Normalize

    return LogNorm(x.min(), x.max()) if _is_log(x) else Normalize(x.min(), x.max())


def _curves(result: SweepResult, ax) -> None:
    (name,) = result.axes
    x = result.axes[name]
    if "critical" in result.maps:
        y = result.maps["critical"]
        ax.plot(x, y, "-", lw=1.8)
        status = result.maps.get("status")
        if status is not None and np.any(status == 2):
            crit = result.attrs.get("critical") or {}
            ax.fill_between(x, 0, 1, where=status == 2, transform=ax.get_xaxis_transform(), color="g", alpha=0.15,
                            label=f"stable for {crit.get('over', '')} up to {crit.get('hi', 'hi')}")
            ax.legend(loc="best")
        ax.set_ylabel(f"{_critical_name(result)} ({result.units.get('critical', '')})")
        if _is_log(y[np.isfinite(y)]) if np.isfinite(y).sum() > 2 else False:
            ax.set_yscale("log")
    else:
        for out in ("growth_rate", "frequency", "damping_ratio"):
            if out in result.maps:
                ax.plot(x, result.maps[out], label=_label(result, out))
        ax.axhline(0.0, color="k", lw=0.8)
        ax.legend(loc="best")
    if _is_log(x):
        ax.set_xscale("log")
    ax.set_xlabel(_label(result, name))
    for dname, values in result.derived.items():
        ax.text(0.01, 0.99, f"{dname} from {values[0]:.4g} to {values[-1]:.4g} {result.units.get(dname, '')}",
                transform=ax.transAxes, va="top", fontsize=8)
    ax.set_title(_title(result, f"critical value over {name}"))
    ax.grid(True, which="both", alpha=0.3)


def _map(result: SweepResult, fig, ax) -> None:
    from matplotlib.colors import LogNorm

    yname, xname = list(result.axes)  # outer axis on y, inner on x
    x, y = result.axes[xname], result.axes[yname]
    if "critical" in result.maps:
        z = result.maps["critical"]
        zlabel = f"{_critical_name(result)} ({result.units.get('critical', '')})"
    else:
        key = next(k for k in ("growth_rate", "frequency", "damping_ratio") if k in result.maps)
        z = result.maps[key]
        zlabel = _label(result, key)
    finite = z[np.isfinite(z)]
    norm = LogNorm(finite.min(), finite.max()) if finite.size and finite.min() > 0 and finite.max() / finite.min() > 20 else None
    mesh = ax.pcolormesh(x, y, z, shading="auto", cmap="magma", norm=norm)
    fig.colorbar(mesh, ax=ax, label=zlabel)
    if "status" in result.maps and np.any(result.maps["status"] == 2):
        stable = (result.maps["status"] == 2).astype(float)
        ax.contourf(x, y, stable, levels=[0.5, 1.5], colors=["#9ad29a"], alpha=0.6)
        ax.contour(x, y, stable, levels=[0.5], colors="g", linewidths=1.2)
        ax.plot([], [], color="#9ad29a", lw=6, label="stable on the whole range")
        ax.legend(loc="lower right", fontsize=8)
    if "growth_rate" in result.maps:
        ax.contour(x, y, result.maps["growth_rate"], levels=[0.0], colors="w", linewidths=1.5)
    _contours(result, ax, x, y)
    if _is_log(x):
        ax.set_xscale("log")
    if _is_log(y):
        ax.set_yscale("log")
    ax.set_xlabel(_label(result, xname))
    ax.set_ylabel(_label(result, yname))
    ax.set_title(_title(result, f"{zlabel} over {yname}, {xname}"))


def _contours(result: SweepResult, ax, x: np.ndarray, y: np.ndarray) -> None:
    text = result.attrs.get("plot_contours")
    if not text:
        return
    from squealjax.models import model as lookup
    from squealjax.sweep.expr import Expression

    mdl = lookup(result.model)
    env: dict[str, object] = dict(mdl.defaults)
    params = result.attrs.get("params") or {}
    env.update({k: float(v) for k, v in params.items()})
    yname, xname = list(result.axes)
    yy, xx = np.meshgrid(y, x, indexing="ij")
    env[xname], env[yname] = xx, yy
    env.update(result.derived)
    expr = Expression.parse(str(text), allowed=set(env))
    values = np.broadcast_to(expr.evaluate(env), xx.shape)
    cs = ax.contour(x, y, values, levels=8, colors="c", linewidths=0.9, linestyles="--")
    ax.clabel(cs, fontsize=7, fmt="%.4g")
    ax.plot([], [], "c--", label=str(result.attrs.get("plot_contour_label") or text))
    ax.legend(loc="lower right", fontsize=8)


def _propensity(result: SweepResult, fig, ax) -> None:
    from squealjax.scatter import propensity

    p = propensity(result)
    crit = result.attrs.get("critical") or {}
    over, unit = crit.get("over", "critical"), result.units.get("critical", "")
    if not p.axes:  # one population: histogram of the critical value
        values = result.maps["critical"][result.done & (result.maps["status"] != 2)]
        ax.hist(values, bins=60, color="tab:blue", alpha=0.8)
        ax.set_xlabel(f"{over}_crit ({unit})")
        ax.set_ylabel("samples")
        text = [f"n = {int(p.n)}", f"mean {float(p.critical_mean):.5g}, std {float(p.critical_std):.3g} {unit}"]
        if float(p.share_stable) > 0:
            text.append(f"{float(p.share_stable):.1%} stable up to {crit.get('hi')}")
        if p.operating is not None:
            ax.axvline(p.operating, color="r", lw=1.5)
            text.append(
                f"P(unstable at {over} = {p.operating:g}) = {float(p.p_unstable):.3f} "
                f"[{float(p.ci_low):.3f}, {float(p.ci_high):.3f}] ({p.confidence:.0%})"
            )
        ax.text(0.98, 0.97, "\n".join(text), transform=ax.transAxes, ha="right", va="top", fontsize=8,
                bbox={"facecolor": "white", "alpha": 0.8})
        ax.set_title(_title(result, f"distribution of {over}_crit under scatter"))
        return
    (name,) = p.axes
    x = p.axes[name]
    if p.operating is not None:
        ax.plot(x, p.p_unstable, "-", color="tab:red", label=f"P(unstable at {over} = {p.operating:g} {unit})")
        ax.fill_between(x, p.ci_low, p.ci_high, color="tab:red", alpha=0.2, label=f"{p.confidence:.0%} interval")
        ax.set_ylabel("probability of instability")
        ax.set_ylim(-0.02, 1.02)
    else:
        q = p.critical_quantiles
        ax.plot(x, q[..., 1], "-", label="median")
        ax.fill_between(x, q[..., 0], q[..., 2], alpha=0.25, label="5 % - 95 %")
        ax.set_ylabel(f"{over}_crit ({unit})")
    if _is_log(x):
        ax.set_xscale("log")
    ax.set_xlabel(_label(result, name))
    ax.legend(loc="best")
    ax.grid(True, alpha=0.3)
    ax.set_title(_title(result, f"squeal propensity over {name}"))
