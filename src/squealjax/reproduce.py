"""The main job: the paper's sweeps, their figures and headline numbers."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from squealjax.errors import SquealjaxError

#: The paper sweeps, in the order they are run; maps are the 10^6-point ones.
PAPER_SWEEPS = (
    "fig09_root_locus",
    "fig10_pad_stiffness",
    "fig11_friction_constant_torque",
    "fig12_radius_constant_torque",
)
MAP_SWEEPS = ("map_friction_preload", "map_stiffness_radius")


def find_sweeps_dir(explicit: Path | None = None) -> Path:
    """The directory holding the shipped sweep files."""
    candidates = [explicit] if explicit else [
        Path(__file__).resolve().parents[2] / "sweeps",  # source checkout / editable install
        Path.cwd() / "sweeps",
    ]
    for c in candidates:
        if c is not None and (c / f"{PAPER_SWEEPS[0]}.toml").exists():
            return c
    raise SquealjaxError(
        f"cannot find the paper's sweep files ({PAPER_SWEEPS[0]}.toml) in "
        f"{', '.join(str(c) for c in candidates)}; pass --sweeps DIR (the repository's sweeps/ folder)"
    )


def reproduce(
    out: Path,
    *,
    sweeps_dir: Path | None,
    skip_maps: bool,
    force: bool,
    runner: Callable,
    echo: Callable[[str], None] = print,
) -> dict[str, float]:
    """Run every paper sweep into ``out`` (HDF5 + PNG) and print a summary table.

    ``runner(spec, path)`` runs one sweep (the CLI passes one with a progress bar).
    Returns the headline numbers.
    """
    import squealjax as sj
    from squealjax.io.hdf5 import load
    from squealjax.rootlocus import plot_branches
    from squealjax.plot import branches_of, plot_result
    from squealjax.sweep.spec import load_spec

    directory = find_sweeps_dir(sweeps_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = PAPER_SWEEPS + (() if skip_maps else MAP_SWEEPS)
    results = {}
    for name in names:
        spec = load_spec(directory / f"{name}.toml")
        h5 = out / f"{name}.h5"
        if force or not h5.exists():
            echo(f"running {name} ({spec.size:,} points)")
            runner(spec, h5)
        results[name] = load(h5)
        plot_result(results[name], out / f"{name}.png")
        if "eigenvalues" in results[name].maps:  # mode identities and a Campbell diagram
            plot_branches(branches_of(results[name]), out / f"{name}_branches.png")

    head: dict[str, float] = {}
    head["Omega_crit at the paper's parameters (rad/s)"] = float(sj.critical("vonwagner", "Omega", 1e-2, 1e4))
    r10 = results["fig10_pad_stiffness"]
    k, c10 = r10.axes["k"], r10.maps["critical"]
    head["Fig. 10: Omega_crit at k = %.3g N/m (rad/s)" % k[0]] = float(c10[0])
    head["Fig. 10: Omega_crit at k = %.3g N/m (rad/s)" % k[-1]] = float(c10[-1])
    r11 = results["fig11_friction_constant_torque"]
    mu, c11 = r11.axes["mu"], r11.maps["critical"]
    head["Fig. 11: Omega_crit at mu = %.2g, N0 = %.4g N (rad/s)" % (mu[0], 1800 / mu[0])] = float(c11[0])
    head["Fig. 11: Omega_crit at mu = %.2g, N0 = %.4g N (rad/s)" % (mu[-1], 1800 / mu[-1])] = float(c11[-1])
    r12 = results["fig12_radius_constant_torque"]
    r, c12 = r12.axes["r"], r12.maps["critical"]
    i = int(np.nanargmin(c12))
    head["Fig. 12: minimum Omega_crit (rad/s)"] = float(c12[i])
    head["Fig. 12: at r (m)"] = float(r[i])
    for name in MAP_SWEEPS if not skip_maps else ():
        m = results[name]
        stable = float(np.mean(m.maps["status"] == sj.Status.STABLE))
        head[f"{name}: share of points stable up to Omega = 1e4 rad/s"] = stable
        head[f"{name}: lowest Omega_crit (rad/s)"] = float(np.nanmin(m.maps["critical"]))

    width = max(len(k) for k in head)
    echo("")
    echo(f"{'headline':<{width}}  value")
    for key, value in head.items():
        # NaN critical value: no instability up to hi (status STABLE)
        echo(f"{key:<{width}}  {'stable up to 1e4' if np.isnan(value) else f'{value:.6g}'}")
    # stable on the whole range ranks above every crossing
    c10s, c11s = np.where(np.isnan(c10), np.inf, c10), np.where(np.isnan(c11), np.inf, c11)
    def falls(c):  # non-increasing along the axis (to rounding), and overall lower at the end
        return bool(np.all(c[:-1] >= c[1:] * (1 - 1e-9)) and c[0] > c[-1])

    trends = [
        ("Fig. 10: Omega_crit rises as k falls", falls(c10s)),
        ("Fig. 11: lower mu (higher N0) is quieter", falls(c11s)),
        ("Fig. 12: interior minimum over r", 0 < i < len(r) - 1),
    ]
    echo("")
    for text, ok in trends:
        echo(f"{text:<{width}}  {'yes' if ok else 'NO'}")
    echo(f"\nfigures and HDF5 files are in {out}/")
    return head
