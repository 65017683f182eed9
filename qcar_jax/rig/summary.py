"""Summaries of a rig run from its log: RMS errors, dB reductions, timing, faults; a plot.

Metrics (per path, over the final window of a phase; window = the last ``rms_window``
samples — §6.3.3 uses the last 10 000 — of the phase, excluding identification's ramp-out):

* ``rms_error_pct`` = 100 · RMS(error) / RMS(signal), the signal being the measured response
  (identify) or the delayed desired response (control);
* ``db_reduction`` = 10 · log10(P_signal / P_error) over the same window, P the power
  envelopes (square low-passed by a 2-pole 0.3 Hz Butterworth over the phase, as
  :func:`qcar_jax.metrics.db_reduction`): how far the error power sits below the power it
  started from (at the start of adaptation the error *is* the signal), the thesis'
  "error-power reduction".

Both equal :func:`qcar_jax.metrics.rms_error_pct` / ``db_reduction`` on the phase's arrays.
"""

from __future__ import annotations

import numpy as np

from qcar_jax.rig.log import STATES, LogData

__all__ = ["percentiles", "phase_metrics", "summarize", "format_summary", "multi_control_metrics", "summarize_multi",
           "format_multi_summary", "plot"]

PATHS = ("sprung", "unsprung")


def percentiles(x) -> dict:
    """``{p50, p90, p99, p999, max, mean, n}`` of a sample of times (NaN when empty)."""
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return {"p50": float("nan"), "p90": float("nan"), "p99": float("nan"), "p999": float("nan"), "max": float("nan"), "mean": float("nan"), "n": 0}
    p = np.percentile(x, [50, 90, 99, 99.9])
    return {"p50": float(p[0]), "p90": float(p[1]), "p99": float(p[2]), "p999": float(p[3]), "max": float(x.max()), "mean": float(x.mean()), "n": int(x.size)}


def phase_metrics(log: LogData, phase: str, rms_window: int | None = None) -> dict | None:
    """Per-path metrics of ``phase`` (``"identify"`` or ``"control"``), or None if absent."""
    hdr = log.header
    opts = hdr.get("options", {})
    fs = float(hdr.get("fs", 1000.0))
    window = int(rms_window or opts.get("rms_window", 10000))
    st = log.column("state")
    rows = np.flatnonzero(st == STATES.index(phase))
    if rows.size == 0:
        return None
    if phase == "identify":
        n_ramp = int(round(float(opts.get("ramp_s", 0.0)) * fs))
        n_id = int(hdr.get("plan", {}).get("n_id", rows.size))
        if rows.size >= n_id and rows.size > 2 * n_ramp:
            rows = rows[: rows.size - n_ramp]
    import scipy.signal

    w = min(window, rows.size)
    out = {"samples": int(rows.size), "window": int(w)}
    sos = scipy.signal.butter(2, 0.3, fs=fs, output="sos")
    for path in PATHS:
        e = log.column(f"error_{path}_g")[rows]
        sig = log.column(f"{path}_g")[rows] if phase == "identify" else log.column(f"target_{path}_g")[rows]
        pe = float(np.mean(e[-w:] ** 2))
        ps = float(np.mean(sig[-w:] ** 2))
        # as qcar_jax.metrics.db_reduction: power envelopes (2-pole 0.3 Hz) over the phase
        env_e = float(np.mean(scipy.signal.sosfilt(sos, e**2)[-w:]))
        env_s = float(np.mean(scipy.signal.sosfilt(sos, sig**2)[-w:]))
        with np.errstate(divide="ignore", invalid="ignore"):
            out[f"rms_error_pct_{path}"] = float(100.0 * np.sqrt(pe / ps)) if ps > 0 else float("nan")
            out[f"db_reduction_{path}"] = float(10.0 * np.log10(env_s / env_e)) if env_e > 0 and env_s > 0 else float("nan")
    return out


def summarize(log: LogData) -> dict:
    """Everything ``qcar rig-log summarize`` prints, as a dict."""
    hdr = log.header
    fs = float(hdr.get("fs", 1000.0))
    period_us = 1e6 / fs
    st = log.column("state") if log.data.shape[0] else np.zeros(0)
    comp = log.column("compute_us") if log.data.shape[0] else np.zeros(0)
    lat = log.column("latency_us") if log.data.shape[0] else np.zeros(0)
    clip = log.column("clip").astype(int) if log.data.shape[0] else np.zeros(0, int)
    by_state = {}
    for name in ("identify", "control"):
        m = st == STATES.index(name)
        if np.any(m):
            by_state[name] = percentiles(comp[m])
    out = {
        "rows": int(log.data.shape[0]),
        "chunks": log.chunks,
        "complete": log.complete,
        "problems": list(log.problems),
        "stop_reason": (log.end or {}).get("stop_reason", "unknown (no end record)"),
        "faults": (log.end or {}).get("faults", []),
        **({"error": log.end["error"]} if isinstance((log.end or {}).get("error"), dict) else {}),
        "metrics": {"identify": phase_metrics(log, "identify"), "control": phase_metrics(log, "control")},
        "timing": {
            "period_us": period_us,
            "compute_us": percentiles(comp),
            "latency_us": percentiles(lat),
            "compute_us_by_state": by_state,
            "deadline_misses": int(np.sum(comp + (log.column("write_us") if log.data.shape[0] else 0) > period_us)),
        },
        "counts": {
            "lost": int(np.sum(log.column("lost"))) if log.data.shape[0] else 0,
            "clipped_stroke": int(np.sum((clip & 1) > 0)),
            "clipped_velocity": int(np.sum((clip & 2) > 0)),
            "clipped_drive": int(np.sum((clip & 4) > 0)),
        },
        "samples_by_state": {name: int(np.sum(st == i)) for i, name in enumerate(STATES)},
    }
    return out


def _fmt(x, spec=".2f"):
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def _db(reduction) -> str:
    """A reduction as a signed level: 20 dB of reduction reads "-20.0 dB"."""
    if reduction is None or not np.isfinite(reduction):
        return "n/a"
    return f"{-reduction:+.1f} dB"


def format_summary(s: dict) -> str:
    """Human-readable lines of a :func:`summarize` (or runner) summary."""
    lines = []
    lines.append(f"stop: {s.get('stop_reason')}")
    for f in s.get("faults", []):
        lines.append(f"  fault: {f['reason']} in {f['state']} at sample {f['seq']} (t = {f['t_s']:.3f} s): {f['detail']}")
    e = s.get("error")
    if isinstance(e, dict):
        lines.append(f"  error: {e.get('exception')} in {e.get('state')} at sample {e.get('seq')}: {e.get('detail')}; "
                     f"ramped to zero from {1e3 * float(e.get('command_m', float('nan'))):.3g} mm")
    for phase in ("identify", "control"):
        m = (s.get("metrics") or {}).get(phase)
        if not m:
            continue
        lines.append(
            f"{phase:9s} ({m['samples']} samples, last {m['window']}): "
            f"RMS error sprung {_fmt(m['rms_error_pct_sprung'])} %, unsprung {_fmt(m['rms_error_pct_unsprung'])} %; "
            f"error power {_db(m['db_reduction_sprung'])} / {_db(m['db_reduction_unsprung'])} re the signal"
        )
        if "validation_rms_error_pct_sprung" in m:  # the models held fixed on the fresh validation segment
            lines.append(f"{'':9s} models held fixed on the validation segment: RMS error sprung "
                         f"{_fmt(m['validation_rms_error_pct_sprung'])} %, unsprung {_fmt(m['validation_rms_error_pct_unsprung'])} %")
    mu = s.get("mu")
    if mu:
        pw = s.get("powers", {})
        mi, mc = mu["identification"], mu["control"]
        lines.append(
            f"steps: identify μ = {mi['raw']['sprung']:.3g} / {mi['raw']['unsprung']:.3g} "
            f"(μ_n {mi['normalized']['sprung']:g} / {mi['normalized']['unsprung']:g}{', NLMS' if mi['nlms'] else ''}; "
            f"excitation power {_fmt(pw.get('excitation_power'), '.3g')} (m/s)²); "
            f"control μ = {mc['raw']['sprung']:.3g} / {mc['raw']['unsprung']:.3g} (μ_n {mc['normalized']['sprung']:g} / {mc['normalized']['unsprung']:g}; "
            f"filtered-reference power {_fmt(pw.get('filtered_reference_power', {}).get('sprung'), '.3g')} / {_fmt(pw.get('filtered_reference_power', {}).get('unsprung'), '.3g')})"
        )
    t = s.get("timing", {})
    c = t.get("compute_us", {})
    lat = t.get("latency_us", {})
    lines.append(
        f"timing: compute p50 {_fmt(c.get('p50'), '.1f')} µs, p99 {_fmt(c.get('p99'), '.1f')} µs, max {_fmt(c.get('max'), '.0f')} µs; "
        f"latency p50 {_fmt(lat.get('p50'), '.1f')} µs, p99 {_fmt(lat.get('p99'), '.1f')} µs; "
        f"deadline misses {t.get('deadline_misses', 0)} (period {_fmt(t.get('period_us'), '.0f')} µs)"
    )
    for name, p in (t.get("compute_us_by_state") or {}).items():
        lines.append(f"  {name:9s} compute p50 {_fmt(p['p50'], '.1f')} µs, p99 {_fmt(p['p99'], '.1f')} µs, max {_fmt(p['max'], '.0f')} µs")
    cnt = s.get("counts", {})
    if cnt:
        lines.append("counts: " + ", ".join(f"{k} {v}" for k, v in cnt.items()))
    b = s.get("backend")
    if b:
        lines.append("backend: " + ", ".join(f"{k} {v}" for k, v in b.items()))
    if "fault_counts" in s:
        lines.append("fault counts: " + ", ".join(f"{k} {v}" for k, v in s["fault_counts"].items()))
    for p in s.get("problems", []):
        lines.append(f"log problem: {p}")
    return "\n".join(lines)


def multi_control_metrics(log: LogData, rms_window: int | None = None) -> dict:
    """A multi-channel log's control metrics: per measurement channel c ``rms_error_pct_c`` =
    100·RMS(error_c)/RMS(target_c) over the last ``rms_window`` control samples, and the max."""
    names = log.header.get("measurements", [])
    window = int(rms_window or log.header.get("options", {}).get("rms_window", 10000))
    rows = np.flatnonzero(log.column("state") == STATES.index("control"))
    w = min(window, rows.size)
    if w == 0:
        return {}
    out = {}
    pct = []
    for c in names:
        e = log.column(f"error_{c}_g")[rows][-w:]
        t = log.column(f"target_{c}_g")[rows][-w:]
        pd = float(np.mean(t**2))
        pct.append(100.0 * float(np.sqrt(np.mean(e**2) / pd)) if pd > 0 else float("nan"))
        out[f"rms_error_pct_{c}"] = pct[-1]
    out["rms_error_pct_max"] = float(np.max(pct)) if np.all(np.isfinite(pct)) else float("nan")
    out["samples"], out["window"] = int(rows.size), int(w)
    return out


def summarize_multi(log: LogData) -> dict:
    """``qcar rig-log summarize`` of a multi-channel log (:mod:`qcar_jax.rig.runner_multi`)."""
    hdr = log.header
    period_us = 1e6 / float(hdr.get("fs", 1000.0))
    n = log.data.shape[0]
    st = log.column("state") if n else np.zeros(0)
    comp = log.column("compute_us") if n else np.zeros(0)
    end = log.end or {}
    return {
        "rows": int(n), "chunks": log.chunks, "complete": log.complete, "problems": list(log.problems),
        "stop_reason": end.get("stop_reason", "unknown (no end record)"), "faults": end.get("faults", []),
        **({"error": end["error"]} if isinstance(end.get("error"), dict) else {}),
        "channels": {"commands": hdr.get("commands", []), "measurements": hdr.get("measurements", [])},
        "metrics": {"control": multi_control_metrics(log) if n else {}},
        "timing": {"period_us": period_us, "compute_us": percentiles(comp),
                   "latency_us": percentiles(log.column("latency_us") if n else np.zeros(0)),
                   "compute_us_by_state": {s: percentiles(comp[st == STATES.index(s)]) for s in ("hold", "control")
                                           if np.any(st == STATES.index(s))},
                   "deadline_misses": int(np.sum(comp + (log.column("write_us") if n else 0) > period_us))},
        "counts": {"lost": int(np.sum(log.column("lost"))) if n else 0,
                   **{f"clipped_{a}": int(np.sum(log.column(f"clip_{a}") > 0)) if n else 0 for a in hdr.get("commands", [])}},
        "samples_by_state": {name: int(np.sum(st == i)) for i, name in enumerate(STATES)},
    }


def format_multi_summary(s: dict) -> str:
    """Human-readable lines of a multi-channel runner summary (:mod:`qcar_jax.rig.runner_multi`)."""
    lines = [f"stop: {s.get('stop_reason')}"]
    for f in s.get("faults", []):
        lines.append(f"  fault: {f['reason']} in {f['state']} at sample {f['seq']} (t = {f['t_s']:.3f} s): {f['detail']}; every actuator ramped down")
    e = s.get("error")
    if isinstance(e, dict):
        lines.append(f"  error: {e.get('exception')} in {e.get('state')} at sample {e.get('seq')}: {e.get('detail')}; every actuator ramped to zero")
    m = (s.get("metrics") or {}).get("control") or {}
    ch = s.get("channels", {}).get("measurements", [])
    if m:
        lines.append(f"control (last {m.get('window')} samples): RMS error % " + ", ".join(f"{c} {_fmt(m.get(f'rms_error_pct_{c}'))}" for c in ch)
                     + f"; max {_fmt(m.get('rms_error_pct_max'))}")
    mu = s.get("mu") or {}
    if mu:
        lines.append("steps: μ " + ", ".join(f"{c} {v:.3g}" for c, v in mu["raw"].items()))
    t = s.get("timing", {})
    c, lat = t.get("compute_us", {}), t.get("latency_us", {})
    lines.append(f"timing: compute p50 {_fmt(c.get('p50'), '.1f')} µs, p99 {_fmt(c.get('p99'), '.1f')} µs, max {_fmt(c.get('max'), '.0f')} µs; "
                 f"latency p99 {_fmt(lat.get('p99'), '.1f')} µs; deadline misses {t.get('deadline_misses', 0)} (period {_fmt(t.get('period_us'), '.0f')} µs)")
    for name, p in (t.get("compute_us_by_state") or {}).items():
        lines.append(f"  {name:9s} compute p50 {_fmt(p['p50'], '.1f')} µs, p99 {_fmt(p['p99'], '.1f')} µs, max {_fmt(p['max'], '.0f')} µs")
    cnt = s.get("counts", {})
    if cnt:
        lines.append("counts: " + ", ".join(f"{k} {v}" for k, v in cnt.items()))
    b = s.get("backend")
    if b:
        lines.append("backend: " + ", ".join(f"{k} {v}" for k, v in b.items()))
    return "\n".join(lines)


def plot(log: LogData, path: str, detail_s: float = 2.0) -> None:
    """Desired vs actual (last ``detail_s`` of control), error power envelope in dB over the
    run, and the displacement command; PNG written atomically to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import scipy.signal

    from qcar_jax.common.io import atomic_path

    fs = float(log.header.get("fs", 1000.0))
    t = log.column("t_s")
    st = log.column("state")
    fig, axes = plt.subplots(4, 1, figsize=(10, 10))
    ctrl = np.flatnonzero(st == STATES.index("control"))
    for i, path_name in enumerate(PATHS):
        ax = axes[i]
        if ctrl.size:
            sel = ctrl[-min(ctrl.size, int(detail_s * fs)) :]
            ax.plot(t[sel], log.column(f"target_{path_name}_g")[sel], label="desired (delayed)")
            ax.plot(t[sel], log.column(f"{path_name}_g")[sel], "--", label="actual")
            ax.legend(fontsize=8, loc="upper right")
        ax.set_ylabel(f"{path_name} [G]")
        ax.set_title(f"{path_name}: desired vs actual, end of control", fontsize=9)
    sos = scipy.signal.butter(2, 0.3, fs=fs, output="sos")
    ax = axes[2]
    for path_name in PATHS:
        e = log.column(f"error_{path_name}_g")
        env = scipy.signal.sosfilt(sos, e**2)
        ax.plot(t, 10 * np.log10(np.maximum(env, 1e-30)), label=f"error power {path_name}")
    for k, name in enumerate(STATES):
        m = st == k
        if np.any(m) and name in ("identify", "control"):
            ax.axvspan(t[m][0], t[m][-1], alpha=0.08, color="C2" if name == "identify" else "C3")
    ax.set_ylabel("dB re 1 G²")
    ax.legend(fontsize=8)
    ax.set_title("error power (squared, 2-pole 0.3 Hz low-pass); shaded: identify, control", fontsize=9)
    axes[3].plot(t, 1e3 * log.column("displacement_m"))
    axes[3].set_ylabel("command [mm]")
    axes[3].set_xlabel("time [s]")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
