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
