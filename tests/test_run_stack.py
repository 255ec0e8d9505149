"""tests/run_stack.py (`make run`'s second half) on stores it must take: a file name that is not
a volume id renders, and a failed render shows the servers' logs instead of a traceback."""

import subprocess
import sys

from conftest import BUILD, ROOT, phantom_store, tool

SCRIPT = ROOT / "tests" / "run_stack.py"


def run_stack(store, out):
    tool("gvx-brickstore"), tool("gvx-render")  # skips (or fails) when they are not built
    return subprocess.run([sys.executable, str(SCRIPT), str(BUILD), str(store), str(out)],
                          capture_output=True, text=True, timeout=600)


def test_a_store_whose_name_is_not_a_volume_id_renders(tmp_path):
    """The store was served under its file's stem, and "my scan.gvx" (or a name with '#' or
    'é') is no volume id: the brick store left it out and the run ended in a traceback on
    "INVALID_ARGUMENT: unknown volume"."""
    store = phantom_store(tmp_path, "p", dims=(32, 32, 32), out=tmp_path / "my scan #1.gvx")
    out = tmp_path / "o.png"
    r = run_stack(store, out)
    assert r.returncode == 0, r.stdout + r.stderr
    assert out.stat().st_size > 0 and "rendered" in r.stdout


def test_a_failed_render_prints_the_servers_logs(tmp_path):
    """A file that is no store: the run exits 1 with the brick store's reason for skipping it
    (from its log, which the script removed with its folder), not a CalledProcessError."""
    bad = tmp_path / "bad.gvx"
    bad.write_bytes(b"not a store\n" * 100)
    r = run_stack(bad, tmp_path / "o.png")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "skipping demo:" in r.stderr and "bad magic" in r.stderr, r.stderr
    assert "rendering" in r.stderr and "Traceback" not in r.stderr, r.stderr
