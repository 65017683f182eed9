import subprocess
import sys

from PIL import Image

from qcar_jax.cli import main


def test_qcar_plant_prints_resonances_and_writes_bode(tmp_path, capsys):
    out = tmp_path / "sub" / "bode.png"
    assert main(["plant", "--bode", str(out)]) == 0
    text = capsys.readouterr().out
    assert "5.13" in text and "29.7" in text
    with Image.open(out) as im:
        assert im.size[0] > 500 and im.size[1] > 400


def test_console_script_entry_point():
    r = subprocess.run([sys.executable, "-m", "qcar_jax.cli", "plant"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "m_s" in r.stdout


def test_no_command_is_usage_error(capsys):
    assert main([]) == 2


def test_qcar_plant_full_car_lists_seven_modes_and_eight_outputs(tmp_path, capsys):
    out = tmp_path / "fc.png"
    assert main(["plant", "--preset", "full_car", "--bode", str(out)]) == 0
    text = capsys.readouterr().out
    modes = [line for line in text.splitlines() if line.strip().startswith("natural")]
    assert len(modes) == 7
    for label in ("body heave", "body pitch", "body roll", "front wheel hop (in phase)", "front wheel hop (anti-phase)",
                  "rear wheel hop (in phase)", "rear wheel hop (anti-phase)"):
        assert sum(label in m for m in modes) == 1, label
    assert "1.276 Hz" in modes[0]  # body heave of the preset
    for name in ("sprung_fl", "sprung_rr", "unsprung_fl", "unsprung_rr"):
        assert any(line.strip().startswith(name) for line in text.splitlines())
    assert "k_s_front    =   22000.0000 N/m" in text and "i_pitch      =    1800.0000 kg m^2" in text
    with Image.open(out) as im:
        assert im.size[0] > 500


def test_qcar_plant_bad_preset_is_usage_error(capsys):
    try:
        rc = main(["plant", "--preset", "eight_post"])
    except SystemExit as e:
        rc = e.code
    assert rc == 2
    assert "full_car" in capsys.readouterr().err
