"""spec.twr: TwrSettings holds every TWR knob with its default once; parse_twr is its one
validator, shared by the sweep's twr: section and qcar compare's TWR variants."""

import dataclasses
import os
import subprocess
import sys

import pytest

from qcar_jax.spec.schema import SpecError
from qcar_jax.spec.signals import Butterworth, ShapedNoise
from qcar_jax.spec.twr import FIELDS, TwrSettings, parse_twr

FS = 1000.0


def test_defaults_are_the_dataclass_and_parse_resolves_noverlap():
    s = parse_twr({}, FS)
    assert s == dataclasses.replace(TwrSettings(), noverlap=2048)
    assert (s.alpha, s.regularization, s.nperseg, s.n_iter, s.band_hz, s.reference) == (1.0, 1e-3, 4096, 8, (0.5, 100.0), "unsprung")
    assert s.excitation == ShapedNoise((Butterworth(4, 60.0),), 0.05)
    assert s.drive_limit_or_inf == float("inf") and list(s.noise_rms_pair) == [0.0, 0.0]
    assert s.id_samples_at(250.0) == 15000
    # every field has a validator whose default is the dataclass's (in the mapping form)
    assert list(FIELDS) == [f.name for f in dataclasses.fields(TwrSettings)]
    d = TwrSettings().to_dict()
    for k, v in FIELDS.items():
        if k != "excitation":
            assert v.default == d[k], k
    assert FIELDS["excitation"].fields["filters"].default == [{"order": 4, "cutoff_hz": 60.0}]
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.alpha = 2.0


def test_round_trip_and_plain_forms():
    raw = {"alpha": 0.5, "reference": [0.2, 1], "band_hz": [1, 40], "noise_rms": [0.01, 0.02], "window": "hamming",
           "nperseg": 512, "noverlap": 128, "id_duration_s": 2, "drive_limit": 0.3,
           "excitation": {"filters": [{"order": 2, "cutoff_hz": 30, "btype": "low"}, {"order": 1, "cutoff_hz": 0.5, "btype": "high"}], "rms": 0.1}}
    s = parse_twr(raw, FS)
    assert s.reference == (0.2, 1.0) and s.band_hz == (1.0, 40.0) and s.noise_rms == (0.01, 0.02) and s.drive_limit == 0.3
    assert s.excitation.filters[1] == Butterworth(1, 0.5, "high") and s.excitation.rms == 0.1
    d = s.to_dict()
    assert d["reference"] == [0.2, 1.0] and d["band_hz"] == [1.0, 40.0] and d["noverlap"] == 128
    assert d["excitation"]["filters"][0] == {"order": 2, "cutoff_hz": 30.0, "btype": "low"}
    assert parse_twr(d, FS) == s and parse_twr(s, FS) == s
    # a filter written without btype is echoed without it
    assert parse_twr({"excitation": {"filters": [{"order": 4, "cutoff_hz": 60.0}], "rms": 0.05}}, FS).to_dict()["excitation"] == \
        {"filters": [{"order": 4, "cutoff_hz": 60.0}], "rms": 0.05}
    # an array window of nperseg weights is kept (as floats)
    w = parse_twr({"nperseg": 8, "id_duration_s": 1.0, "window": [1] * 8}, FS).window
    assert w == (1.0,) * 8


@pytest.mark.parametrize("cfg, where, message", [
    ({"alpha": 0}, "alpha", "must be a number > 0"),
    ({"nperseg": 2048, "id_duration_s": 1.0}, "nperseg", "identification record (1000 samples"),
    ({"noverlap": 4096}, "noverlap", "must be < nperseg (4096)"),
    ({"window": "nope"}, "window", "unknown window name"),
    ({"window": [1, 2]}, "window", "shape (4096,)"),
    ({"band_hz": [1, 600]}, "band_hz", "fs/2 = 500"),
    ({"n_iter": 1001}, "n_iter", "<= 1000"),
    ({"alhpa": 1}, "alhpa", "did you mean 'alpha'"),
    ({"id_duration_s": 1e6}, "id_duration_s", "more than the 100000000 allowed"),
])
def test_errors_are_named_under_where(cfg, where, message):
    with pytest.raises(SpecError) as e:
        parse_twr(cfg, FS, where="cases[1].twr.variants[0]")
    assert e.value.path == f"cases[1].twr.variants[0].{where}"
    assert message in e.value.detail


def test_sweep_twr_section_is_the_same_validator():
    from qcar_jax.sweep.config import TWR, SweepError, parse_sweep

    # the sweep's defaults are TwrSettings' (but seed: null and the normalised filters)
    d = TwrSettings().to_dict()
    for k, v in TWR.fields.items():
        if k not in ("seed", "excitation"):
            assert v.default == d[k], k
    assert TWR.fields["seed"].default is None
    assert TWR.fields["excitation"].fields["filters"].default == [{"order": 4, "cutoff_hz": 60.0, "btype": "low"}]
    base = {"name": "t", "stage": "twr", "duration_s": 2.0, "twr": {"id_duration_s": 1.0, "nperseg": 256}}
    with pytest.raises(SweepError) as e:
        parse_sweep({**base, "parameters": {"twr.nperseg": {"values": [256, 2048]}}})
    assert e.value.path == 'parameters["twr.nperseg"].values[1]' and "identification record (1000 samples" in e.value.detail
    with pytest.raises(SweepError) as e:
        parse_sweep({**base, "twr": {"window": "nope"}})
    assert e.value.path == "twr.window"


def test_spec_twr_imports_no_jax():
    """Validating a compare file's TWR variants no longer imports JAX (qcar_jax.twr)."""
    path = os.path.join(os.path.dirname(__file__), "..", "sweeps", "compare_thesis.yaml")
    code = f"import sys, qcar_jax.spec.twr, qcar_jax.studies.compare as c; c.load({path!r}); print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
