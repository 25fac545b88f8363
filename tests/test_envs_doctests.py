"""The CLI imports no simulator or torch (the envs' doctests run in tests/test_doctests.py, with every module's)."""


def test_cli_import_stays_light():
    import subprocess
    import sys

    code = ("import sys; from eebench.cli import app; "
            "print(sorted(m for m in ('torch', 'mujoco', 'lerobot', 'metaworld') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
