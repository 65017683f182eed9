"""``qcar rig``: run the rig from exported settings — identify, hold, control — and summarise.

Never imports JAX. Writes into ``--log DIR`` (a new or empty directory; an earlier run's
directory only with ``--overwrite``, which first removes the files listed here):
``rig.log`` (every sample), ``summary.json``, ``settings.yaml`` (the validated settings used),
``models.npz`` (the identified models), ``controller.npz`` (the final controller).
A multi-channel settings file (``schema: qcar-rig-settings-multi/1``, the full car: 4 actuators,
8 accelerometers) runs :class:`qcar_jax.rig.runner_multi.MultiRunner` instead (no identification:
the models are ``best_models.npz`` beside the settings, or ``--models``; ``controller.npz`` holds
weights (n_cmd, n_ref, n_taps)); ``--backend sim`` is then the linear full car and the synthetic
desired its response to an ISO 8608 class-C road at 20 m/s; ``--daq-ai`` / ``--daq-ao`` take
channel lists with ranges (``Dev1/ai0:7``, ``Dev1/ao0:3``; the defaults become those).
Exit status: 0 completed, 3 stopped by a fault or an error in the loop (after the ramp to
zero), 130 stopped by SIGINT/SIGTERM/SIGHUP (after an orderly ramp-down), 2 bad input,
1 no target answered / no driver (nothing ran).
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import os
import sys
import time

from qcar_jax.common.io import short_repr

DESIRED_COLUMNS = (("sprung", "unsprung"), ("sprung_g", "unsprung_g"))
MAX_DESIRED_BYTES = 512 << 20  # a CSV of an hour at 1 kHz is about 150 MB
#: what ``qcar rig`` writes into its run directory (all of it removed first by --overwrite)
RUN_OUTPUTS = ("rig.log", "summary.json", "settings.yaml", "models.npz", "controller.npz")


def check_range(flag: str, value, low: float, high: float, low_open: bool = False) -> float:
    """``value`` as a float when finite and in [low, high] (``(low, high]`` with ``low_open``);
    else a :class:`~qcar_jax.spec.schema.SpecError` naming ``flag`` (``--stroke-mm: must be ...``)
    and the range."""
    from qcar_jax.spec.schema import SpecError

    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        v = math.nan
    if not (math.isfinite(v) and (v > low if low_open else v >= low) and v <= high):
        raise SpecError(flag, f"must be a finite number in {'(' if low_open else '['}{low:g}, {high:g}], got {short_repr(value)}")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--settings", required=True, metavar="FILE", help="rig settings (best.yaml, schema qcar-rig-settings/1)")
    p.add_argument("--backend", default="sim", choices=("sim", "udp", "daqmx"), help="I/O backend (default sim)")
    p.add_argument("--duration", type=float, metavar="S", help="control duration [s] (default: the desired signal's length)")
    p.add_argument("--log", metavar="DIR", help="run directory for rig.log and summary.json: new or empty (default rig_runs/<UTC time>)")
    p.add_argument("--overwrite", action="store_true", help="reuse an existing --log DIR: its earlier run's files are removed first")
    p.add_argument("--desired", metavar="FILE", help="desired response: CSV with a header (columns sprung, unsprung [G]) or .npy (n, 2); "
                   "'synthetic' = shaped noise through the model (default for --backend sim)")
    p.add_argument("--desired-rms", type=float, metavar="M_S", help="synthetic desired: rms road velocity [m/s] (default: the excitation rms)")
    p.add_argument("--models", metavar="FILE.npz", help="use these identified models (array 'models' (2, L_id)) and skip identification")
    p.add_argument("--id-duration", type=float, metavar="S", help="identification duration [s] (default identification.duration_s)")
    p.add_argument("--fast", action="store_true", help="sim/udp: run as fast as possible instead of real time")
    p.add_argument("--seed", type=int, default=0, help="seed of the excitation and synthetic signals (default 0)")
    g = p.add_argument_group("sim backend")
    g.add_argument("--plant", default="linear", metavar="NAME|FILE.yaml",
                   help="simulated plant: linear (default, the thesis quarter car), ideal, rig_like, or a YAML file in the sweep's "
                        "plant: schema (parameters, effects; a qcar fit-rig twin too); its input_delay_samples is the rig protocol's own")
    g.add_argument("--noise-g", type=float, default=0.0, help="rms sensor noise [G] (default 0)")
    g = p.add_argument_group("udp backend")
    g.add_argument("--host", default="127.0.0.1", help="target host (default 127.0.0.1)")
    g.add_argument("--port", type=int, default=15000, help="target port (default 15000)")
    g.add_argument("--udp-timeout", type=float, default=0.05, metavar="S", help="read timeout per sample [s] (default 0.05)")
    g.add_argument("--key-file", metavar="FILE", help="shared key: authenticate every datagram with HMAC-SHA256 (the target needs the same key)")
    g = p.add_argument_group("daqmx backend")
    g.add_argument("--daq-ai", default="Dev1/ai0,Dev1/ai1", help="accelerometer channels sprung,unsprung (default Dev1/ai0,Dev1/ai1)")
    g.add_argument("--daq-ao", default="Dev1/ao0", help="displacement command channel (default Dev1/ao0)")
    g.add_argument("--daq-sensitivity", type=float, default=0.5, metavar="V_PER_G", help="accelerometer sensitivity [V/G] (default 0.5)")
    g.add_argument("--daq-volts-per-mm", type=float, default=10.0 / 76.2, help="command scaling [V/mm] (default 10 V per 76.2 mm)")
    g = p.add_argument_group("safety and actuator")
    g.add_argument("--stroke-mm", type=float, default=76.2, help="stroke limit ± [mm] (default 76.2 = 3 in)")
    g.add_argument("--velocity-limit", type=float, default=1.0, metavar="M_S", help="actuator velocity limit [m/s] (default 1.0)")
    g.add_argument("--drift-corner-hz", type=float, default=0.1, help="drift removal: leaky-integrator corner [Hz] (default 0.1; 0 = none)")
    g.add_argument("--ramp-s", type=float, default=1.0, help="drive ramp in/out [s] (default 1)")
    g.add_argument("--ramp-down-s", type=float, default=0.25, help="stop / fault ramp to zero [s], <= 0.5 (default 0.25)")
    g.add_argument("--hold-s", type=float, default=0.5, help="hold between identification and control [s] (default 0.5)")
    g.add_argument("--accel-range-g", type=float, default=10.0, help="accelerometer range ± [G] (default 10)")
    g.add_argument("--divergence-db", type=float, default=20.0, help="fault when the error power rises this far above its minimum (default 20)")
    g.add_argument("--max-lost-burst", type=int, default=20, metavar="N", help="fault when more than N consecutive samples are lost (default 20)")
    g.add_argument("--max-silence", type=float, metavar="S", help="fault after this long without a sample (default 0.05; 0.5 with --fast)")
    p.add_argument("--quiet", action="store_true", help="print only the final summary line")


def load_desired(path: str):
    """``(n, 2)`` [sprung, unsprung] G from a ``.npy`` or a CSV with a header row.

    CSV columns: ``sprung``/``unsprung`` (or ``sprung_g``/``unsprung_g``), any others (e.g.
    time) ignored; a header of exactly two unnamed columns is read in that order.
    """
    import numpy as np

    from qcar_jax.common.io import decode_text, read_bytes_bounded

    if not os.path.exists(path):
        raise FileNotFoundError(f"--desired: no such file {path}")
    label = f"--desired {path}"
    raw = read_bytes_bounded(path, MAX_DESIRED_BYTES, label)
    if path.endswith(".npy"):
        try:
            d = np.load(io.BytesIO(raw), allow_pickle=False)
        except Exception as exc:
            why = "an object array (pickled Python objects are not loaded)" if "allow_pickle" in str(exc) else short_repr(str(exc), 120)
            raise ValueError(f"{label}: not a readable .npy file: {why}") from None
        if not isinstance(d, np.ndarray) or d.dtype.kind not in "iuf":
            raise ValueError(f"{label}: must hold real numbers (float64), got dtype {getattr(d, 'dtype', type(d).__name__)}")
    else:
        try:
            rows = list(csv.reader(io.StringIO(decode_text(raw, label), newline="")))
        except csv.Error as exc:
            raise ValueError(f"{label}: not a readable CSV file: {short_repr(str(exc), 120)}") from None
        if len(rows) < 2:
            raise ValueError(f"--desired {path}: needs a header row and at least one data row")
        header = [h.strip().lower() for h in rows[0]]
        idx = None
        for names in DESIRED_COLUMNS:
            if all(n in header for n in names):
                idx = [header.index(n) for n in names]
                break
        if idx is None:
            if len(header) == 2 and not any(c.replace(".", "").replace("-", "").replace("e", "").isdigit() for c in header):
                idx = [0, 1]
            else:
                raise ValueError(f"--desired {path}: the header has no columns 'sprung' and 'unsprung' (G) ({len(header)} columns)")
        try:
            d = np.array([[float(r[i]) for i in idx] for r in rows[1:] if r], dtype=float)
        except (ValueError, IndexError):
            bad = next(k for k, r in enumerate(rows[1:], start=2) if r and not _numeric_row(r, idx))
            raise ValueError(f"--desired {path}: line {bad}: a non-numeric or missing value in the sprung/unsprung columns") from None
    d = np.asarray(d, dtype=float)
    if d.ndim != 2 or d.shape[1] != 2 or d.shape[0] < 1:
        raise ValueError(f"--desired {path}: must be (n, 2) [sprung, unsprung] in G, got shape {d.shape}")
    if not np.all(np.isfinite(d)):
        raise ValueError(f"--desired {path}: contains non-finite values")
    return d


def _numeric_row(row, idx) -> bool:
    try:
        [float(row[i]) for i in idx]
    except (ValueError, IndexError):
        return False
    return True


PLANTS = ("linear", "ideal", "rig_like")


def make_plant(name: str, fs: float, noise_g: float, seed: int):
    """The sim backend's plant: ``linear`` (the thesis quarter car, :mod:`plant_numpy`), or a
    preset of :class:`qcar_jax.common.effects_numpy.NumpyRigPlant` (``ideal``, ``rig_like``:
    actuator loop, sensor chain, friction, nonlinear damper and spring, tire lift-off).
    ``noise_g`` > 0 sets the sensor noise floor [G rms]."""
    from qcar_jax.common.plant_numpy import LinearQuarterCar, thesis_params

    if name == "linear":
        return LinearQuarterCar(fs=fs, noise_g=noise_g, seed=seed)
    if name.endswith((".yaml", ".yml")) or os.path.isfile(name):
        return plant_from_file(name, fs, noise_g, seed)
    if name in ("ideal", "rig_like"):
        from qcar_jax.common.effects_numpy import NumpyRigPlant

        effects = {"preset": name}
        if noise_g > 0:
            effects.update(sensor_noise=True, noise_rms_g=float(noise_g))
        return NumpyRigPlant(thesis_params(), effects, fs=fs, seed=seed)
    from qcar_jax.common.io import did_you_mean

    raise ValueError(f"--plant: unknown plant {short_repr(name)}{did_you_mean(name, PLANTS)}; allowed: {', '.join(PLANTS)}")


def plant_from_file(path: str, fs: float, noise_g: float, seed: int):
    """``--plant FILE.yaml``: :func:`qcar_jax.rig.backends.plant_from_file` (the plant file's
    quarter car and effects as the numpy rig plant)."""
    from qcar_jax.rig.backends import plant_from_file as from_file

    return from_file(path, fs, noise_g, seed)


def _options(args):
    from qcar_jax.rig.runner import RigOptions

    check_range("--stroke-mm", args.stroke_mm, 0.0, 1e3 * RigOptions.RANGES["stroke_m"][1], low_open=True)  # in mm, the flag's unit
    try:
        return RigOptions(
            stroke_m=args.stroke_mm * 1e-3,
            velocity_limit_m_s=args.velocity_limit,
            drift_corner_hz=args.drift_corner_hz,
            ramp_s=args.ramp_s,
            ramp_down_s=args.ramp_down_s,
            hold_s=args.hold_s,
            id_duration_s=args.id_duration,
            control_duration_s=args.duration,
            accel_range_g=args.accel_range_g,
            divergence_db=args.divergence_db,
            max_lost_burst=args.max_lost_burst,
            max_silence_s=args.max_silence if args.max_silence is not None else (0.5 if args.fast else 0.05),
            seed=args.seed,
        )
    except ValueError as exc:
        # RigOptions names its fields; point at the CLI flag instead
        msg = str(exc)
        for field, flag in (("stroke_m", "--stroke-mm"), ("velocity_limit_m_s", "--velocity-limit"), ("drift_corner_hz", "--drift-corner-hz"),
                            ("ramp_down_s", "--ramp-down-s"), ("ramp_s", "--ramp-s"), ("hold_s", "--hold-s"), ("id_duration_s", "--id-duration"),
                            ("control_duration_s", "--duration"), ("accel_range_g", "--accel-range-g"), ("divergence_db", "--divergence-db"),
                            ("max_lost_burst", "--max-lost-burst"), ("max_silence_s", "--max-silence"), ("seed", "--seed")):
            if msg.startswith(field + " "):
                msg = flag + ":" + msg[len(field):]
                break
        raise ValueError(msg) from None


def resolve_host(host: str, port: int) -> None:
    """``ValueError`` naming ``--host`` / ``--port`` unless ``host:port`` is a usable IPv4 UDP address."""
    import socket

    if isinstance(port, bool) or not 1 <= port <= 65535:
        raise ValueError(f"--port: must be an integer in [1, 65535], got {port}")
    try:
        socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError, ValueError) as exc:
        why = exc.strerror if isinstance(exc, socket.gaierror) and exc.strerror else str(exc)
        raise ValueError(f"--host: cannot resolve {short_repr(host)} to an IPv4 address: {why}") from None


def check_run_dir(out: str, overwrite: bool) -> bool:
    """Refuse a ``--log`` that is not a directory, or an existing non-empty one without
    ``--overwrite``. Returns whether the directory exists (nothing is changed here)."""
    if os.path.lexists(out) and not os.path.isdir(out):
        raise ValueError(f"--log {out}: exists and is not a directory")
    if not os.path.isdir(out):
        return False
    try:
        entries = os.listdir(out)
    except OSError as exc:
        raise ValueError(f"--log {out}: cannot read the directory: {exc.strerror}") from None
    if entries and not overwrite:
        ours = [e for e in RUN_OUTPUTS if e in entries]
        what = f"an earlier run ({', '.join(ours)})" if ours else f"{len(entries)} other files"
        raise ValueError(f"--log {out}: the directory holds {what}; give a new directory, or --overwrite to replace the run")
    for name in RUN_OUTPUTS:
        p = os.path.join(out, name)
        if os.path.isdir(p) and not os.path.islink(p):
            raise ValueError(f"--log {out}: {name} is a directory; remove it first")
    return True


def clear_run_dir(out: str) -> None:
    """Remove the files an earlier run left in ``out`` (links themselves, never their targets)."""
    for name in RUN_OUTPUTS:
        try:
            os.unlink(os.path.join(out, name))
        except FileNotFoundError:
            pass


def _is_multi(path: str) -> bool:
    """Whether ``path`` is a multi-channel settings file (anything unreadable: not; the
    one-actuator path then reports the problem as before)."""
    from qcar_jax.spec.rig_settings import MULTI_SCHEMA, settings_schema

    try:
        return settings_schema(path) == MULTI_SCHEMA
    except (ValueError, OSError):
        return False


def run(args) -> int:
    import numpy as np

    if _is_multi(args.settings):
        return run_multi(args)

    from qcar_jax.common import model_files
    from qcar_jax.common.io import write_json_atomic
    from qcar_jax.common.plant_numpy import simulated_desired
    from qcar_jax.rig import backends
    from qcar_jax.rig.log import LOG_NAME
    from qcar_jax.rig.runner import RigError, Runner
    from qcar_jax.rig.wire import load_key
    from qcar_jax.spec.rig_settings import RigSettings, init_file_path

    out = args.log or os.path.join("rig_runs", time.strftime("%Y%m%d-%H%M%S", time.gmtime()))
    existed = check_run_dir(out, args.overwrite)
    spec = RigSettings.from_rig(args.settings)  # errors name the file and the key
    s = spec.to_rig()
    fs = s["fs"]
    options = _options(args)
    check_range("--noise-g", args.noise_g, 0.0, 10.0)
    init_weights = None
    if s["control"]["init"] == "file":  # relative to the settings file's folder
        init_weights = model_files.load_controller(init_file_path(args.settings, s["control"]["init_file"]),
                                                   s["control"]["n_taps"])
    models = None
    if args.models:
        models = model_files.load_models(args.models, s["identification"]["n_taps"])
    desired_src = args.desired or ("synthetic" if args.backend == "sim" else None)
    if desired_src is None:
        raise ValueError(f"--desired: required with --backend {args.backend}: a FILE (or synthetic)")
    if desired_src == "synthetic":
        dur = args.duration if args.duration is not None else 60.0
        rms = args.desired_rms if args.desired_rms is not None else s["identification"]["excitation"]["rms"]
        check_range("--desired-rms", rms, 0.0, 10.0, low_open=True)
        desired = simulated_desired(int(round(dur * fs)), fs, np.random.default_rng(args.seed + 1), rms=rms)
    else:
        desired = load_desired(desired_src)

    pacing = "fast" if args.fast else "realtime"
    if args.backend == "sim":
        if args.key_file:
            raise ValueError("--key-file: only with --backend udp")
        backend = backends.SimBackend(make_plant(args.plant, fs, args.noise_g, args.seed + 2), fs=fs, pacing=pacing)
    elif args.backend == "udp":
        check_range("--udp-timeout", args.udp_timeout, 0.0, 1.0, low_open=True)
        resolve_host(args.host, args.port)
        key = load_key(args.key_file) if args.key_file else None
        backend = backends.UDPBackend(args.host, args.port, fs=fs, timeout_s=args.udp_timeout, key=key)
    else:
        check_range("--daq-sensitivity", args.daq_sensitivity, 0.0, 100.0, low_open=True)
        check_range("--daq-volts-per-mm", args.daq_volts_per_mm, 0.0, 100.0, low_open=True)
        backend = backends.DAQmxBackend(
            ai_channels=tuple(c.strip() for c in args.daq_ai.split(",")),
            ao_channel=args.daq_ao,
            fs=fs,
            sensitivity_v_per_g=args.daq_sensitivity,
            volts_per_m=args.daq_volts_per_mm * 1e3,
        )

    try:
        runner = Runner(  # validates the plan (raises ValueError) before anything is written
            spec, backend, desired, options, models=models, log_path=os.path.join(out, LOG_NAME), init_weights=init_weights,
            log_header={"command": "qcar rig", "settings_file": os.path.abspath(args.settings), "desired": desired_src, "backend_name": args.backend},
        )
    except ValueError as exc:
        raise _named_desired_error(exc, desired_src) from None
    _start_run_dir(out, existed, spec)
    if not args.quiet:
        pl = runner.plan
        print(f"qcar rig: backend {args.backend}{f' ({pacing})' if args.backend == 'sim' else ''}, log {out}")
        print(f"  identify {pl.n_id_adapt / fs:g} s + validate {(pl.n_id - pl.n_id_adapt) / fs:g} s (models held fixed), "
              f"control {pl.n_control / fs:g} s; excitation power {pl.excitation_power:.3g} (m/s)^2")
    error = None
    try:
        summary = runner.run()
    except (ImportError, ConnectionError) as exc:  # no driver / no target: nothing ran, nothing kept
        os.unlink(os.path.join(out, "settings.yaml"))
        if not existed:
            os.rmdir(out)
        print(f"qcar rig: error: {exc}", file=sys.stderr)
        return 1
    except RigError as exc:  # an error in the loop: the command was ramped to zero, the log finished
        error, summary = exc, exc.summary
    if getattr(runner, "models", None) is not None:
        model_files.dump_models(os.path.join(out, "models.npz"), runner.models)
    if getattr(runner, "controller", None) is not None:
        model_files.dump_controller(os.path.join(out, "controller.npz"), runner.controller)
    if summary is not None:
        summary["log"] = os.path.join(out, LOG_NAME)
        write_json_atomic(os.path.join(out, "summary.json"), summary)
    if error is not None:
        _say(f"qcar rig: error: {error}", sys.stderr)
        return 3
    from qcar_jax.rig.summary import format_summary

    _say(format_summary(summary) + f"\nsummary: {os.path.join(out, 'summary.json')}", sys.stdout)
    return {"completed": 0, "fault": 3, "signal": 130}.get(summary["stop_reason"], 1)


def _named_desired_error(exc: ValueError, desired_src) -> ValueError:
    """A runner's ``desired: ...`` error as one naming the flag and the file (``--desired SRC: ...``)."""
    msg = str(exc)
    if msg.startswith("desired:"):
        msg = f"--desired {desired_src}:" + msg[len("desired:"):]
    return ValueError(msg)


def _start_run_dir(out: str, existed: bool, spec) -> None:
    """All input checked: the run directory, emptied of an earlier run's files or made, with the
    settings the run uses (``settings.yaml``)."""
    if existed:
        clear_run_dir(out)
    else:
        os.makedirs(out)
    spec.dump(os.path.join(out, "settings.yaml"))


def _say(text: str, stream) -> None:
    """Print, unless the terminal is gone (SIGHUP: everything is already on disk)."""
    try:
        print(text, file=stream, flush=True)
    except OSError:
        pass


# --------------------------------------------------------------------------- several channels (the full car)
QUARTER_DAQ_AI, QUARTER_DAQ_AO = "Dev1/ai0,Dev1/ai1", "Dev1/ao0"  # the flags' defaults (one actuator)
SYNTHETIC_ROAD = {"iso8608_class": "C", "speed_m_s": 20.0}  # --desired synthetic, full car


def load_desired_multi(path: str, names):
    """``(n, M)`` [G] from a ``.npy`` ``(n, M)`` or a CSV whose header names every measurement
    channel (``names``; other columns ignored), in the settings' channel order."""
    import numpy as np

    from qcar_jax.common.io import decode_text, read_bytes_bounded

    names = list(names)
    label = f"--desired {path}"
    if not os.path.exists(path):
        raise FileNotFoundError(f"--desired: no such file {path}")
    raw = read_bytes_bounded(path, MAX_DESIRED_BYTES, label)
    if path.endswith(".npy"):
        try:
            d = np.load(io.BytesIO(raw), allow_pickle=False)
        except Exception as exc:
            raise ValueError(f"{label}: not a readable .npy file: {short_repr(str(exc), 120)}") from None
        if not isinstance(d, np.ndarray) or d.dtype.kind not in "iuf":
            raise ValueError(f"{label}: must hold real numbers (float64)")
    else:
        rows = list(csv.reader(io.StringIO(decode_text(raw, label), newline="")))
        if len(rows) < 2:
            raise ValueError(f"{label}: needs a header row and at least one data row")
        header = [h.strip().lower() for h in rows[0]]
        missing = [c for c in names if c not in header]
        if missing:
            raise ValueError(f"{label}: the header has no column {missing[0]!r}; it needs one per measurement channel {names}")
        idx = [header.index(c) for c in names]
        try:
            d = np.array([[float(r[i]) for i in idx] for r in rows[1:] if r], dtype=float)
        except (ValueError, IndexError):
            raise ValueError(f"{label}: a non-numeric or missing value in the channel columns") from None
    d = np.asarray(d, dtype=float)
    if d.ndim != 2 or d.shape[1] != len(names) or d.shape[0] < 1:
        raise ValueError(f"{label}: must be (n, {len(names)}) (one column per measurement channel {names}) in G, got shape {d.shape}")
    if not np.all(np.isfinite(d)):
        raise ValueError(f"{label}: contains non-finite values")
    return d


def _multi_backend(args, spec, pacing):
    from qcar_jax.common.plant_numpy import CORNERS, FULL_CAR_OUTPUTS, LinearFullCar
    from qcar_jax.rig import backends
    from qcar_jax.rig.wire import load_key

    M, N, fs = len(spec.measurements), len(spec.commands), spec.fs
    if args.backend == "sim":
        if args.key_file:
            raise ValueError("--key-file: only with --backend udp")
        if args.plant != "linear":
            raise ValueError(f"--plant: the multi-channel sim backend has the linear full car only (linear), got {short_repr(args.plant)}")
        if spec.measurements != FULL_CAR_OUTPUTS or spec.commands != CORNERS:
            raise ValueError(f"--backend sim: the simulated full car has channels commands {list(CORNERS)}, measurements "
                             f"{list(FULL_CAR_OUTPUTS)}; the settings have {list(spec.commands)}, {list(spec.measurements)}")
        return backends.MultiSimBackend(LinearFullCar(fs, noise_g=args.noise_g, seed=args.seed + 2), fs=fs, pacing=pacing)
    if args.backend == "udp":
        check_range("--udp-timeout", args.udp_timeout, 0.0, 1.0, low_open=True)
        resolve_host(args.host, args.port)
        key = load_key(args.key_file) if args.key_file else None
        return backends.MultiUDPBackend(M, N, host=args.host, port=args.port, fs=fs, timeout_s=args.udp_timeout, key=key)
    check_range("--daq-sensitivity", args.daq_sensitivity, 0.0, 100.0, low_open=True)
    check_range("--daq-volts-per-mm", args.daq_volts_per_mm, 0.0, 100.0, low_open=True)
    ai = args.daq_ai if args.daq_ai != QUARTER_DAQ_AI else f"Dev1/ai0:{M - 1}"
    ao = args.daq_ao if args.daq_ao != QUARTER_DAQ_AO else f"Dev1/ao0:{N - 1}"
    return backends.MultiDAQmxBackend(
        backends.parse_channel_list(ai, "--daq-ai", "ai", M), backends.parse_channel_list(ao, "--daq-ao", "ao", N),
        fs=fs, sensitivity_v_per_g=args.daq_sensitivity, volts_per_m=args.daq_volts_per_mm * 1e3)


def run_multi(args) -> int:
    """``qcar rig`` with a multi-channel settings file (the module docstring)."""
    from qcar_jax.common import model_files
    from qcar_jax.common.io import write_json_atomic
    from qcar_jax.rig.log import LOG_NAME
    from qcar_jax.rig.runner import RigError
    from qcar_jax.rig.runner_multi import MultiRunner
    from qcar_jax.rig.summary import format_multi_summary
    from qcar_jax.spec.rig_settings import MultiRigSettings, init_file_path, models_path

    out = args.log or os.path.join("rig_runs", time.strftime("%Y%m%d-%H%M%S", time.gmtime()))
    existed = check_run_dir(out, args.overwrite)
    spec = MultiRigSettings.from_rig(args.settings)
    options = _options(args)
    check_range("--noise-g", args.noise_g, 0.0, 10.0)
    for flag, value in (("--id-duration", args.id_duration), ("--desired-rms", args.desired_rms)):
        if value is not None:
            raise ValueError(f"{flag}: not with a multi-channel settings file (no identification on the rig; the synthetic "
                             "desired is a road response)")
    models = model_files.load_multi_models(args.models or models_path(args.settings), spec.measurements, spec.commands,
                                           spec.id_n_taps)
    init_weights = None
    if spec.init == "file":
        shape = (len(spec.commands), spec.reference_mix.shape[1], spec.n_taps)
        init_weights = model_files.load_multi_controller(init_file_path(args.settings, spec.init_file), shape)
    desired_src = args.desired or ("synthetic" if args.backend == "sim" else None)
    if desired_src is None:
        raise ValueError(f"--desired: required with --backend {args.backend}: a FILE (.npy or CSV, one column per measurement channel)")
    if desired_src == "synthetic":
        if args.backend != "sim":
            raise ValueError("--desired synthetic: only with --backend sim")
        from qcar_jax.common.road import full_car_road_response

        desired = full_car_road_response(args.duration if args.duration is not None else 60.0, spec.fs, args.seed + 1,
                                         SYNTHETIC_ROAD["iso8608_class"], SYNTHETIC_ROAD["speed_m_s"])
    else:
        desired = load_desired_multi(desired_src, spec.measurements)
    pacing = "fast" if args.fast else "realtime"
    backend = _multi_backend(args, spec, pacing)
    try:
        runner = MultiRunner(spec, backend, desired, models, options, log_path=os.path.join(out, LOG_NAME), init_weights=init_weights,
                             log_header={"command": "qcar rig", "settings_file": os.path.abspath(args.settings),
                                         "desired": desired_src, "backend_name": args.backend})
    except ValueError as exc:
        raise _named_desired_error(exc, desired_src) from None
    _start_run_dir(out, existed, spec)
    if not args.quiet:
        pl = runner.plan
        print(f"qcar rig: {len(spec.commands)} actuators, {len(spec.measurements)} accelerometers; backend {args.backend}"
              f"{f' ({pacing})' if args.backend == 'sim' else ''}, log {out}; control {pl.n_control / spec.fs:g} s")
    error = None
    try:
        summary = runner.run()
    except (ImportError, ConnectionError) as exc:
        os.unlink(os.path.join(out, "settings.yaml"))
        if not existed:
            os.rmdir(out)
        print(f"qcar rig: error: {exc}", file=sys.stderr)
        return 1
    except RigError as exc:
        error, summary = exc, exc.summary
    if getattr(runner, "controller", None) is not None:
        model_files.dump_multi_controller(os.path.join(out, "controller.npz"), runner.controller)
    if summary is not None:
        summary["log"] = os.path.join(out, LOG_NAME)
        write_json_atomic(os.path.join(out, "summary.json"), summary)
    if error is not None:
        _say(f"qcar rig: error: {error}", sys.stderr)
        return 3
    _say(format_multi_summary(summary) + f"\nsummary: {os.path.join(out, 'summary.json')}", sys.stdout)
    return {"completed": 0, "fault": 3, "signal": 130}.get(summary["stop_reason"], 1)
