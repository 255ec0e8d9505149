"""`make run`, second half: the whole stack on loopback. Starts gvx-brickstore over a folder of
stores and a render node (GPU when present, else CPU), renders one converged image through the
services with `python -m gvx_client snap`, prints what happened, and stops both servers.

    python tests/run_stack.py BUILD_DIR STORE.gvx OUT.png

The store is served under the volume id "demo" whatever its file is called: a file name is not
always a volume id (letters, digits, '_', '-', '.'), and it may name the patient, which the
servers' logs should not. When the render fails, both servers' logs are printed, then the
script exits with status 1.
"""

import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


VOLUME = "demo"


def start(argv, log):
    with open(log, "wb") as f:  # the child keeps its own descriptor
        p = subprocess.Popen([str(a) for a in argv], stdout=subprocess.DEVNULL, stderr=f)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        m = re.findall(r"listening on \S+ port (\d+)", Path(log).read_text(errors="replace"))
        if m:
            return p, int(m[-1])
        if p.poll() is not None:
            break
        time.sleep(0.05)
    p.kill()
    raise SystemExit(f"{argv[0]} did not start:\n{Path(log).read_text(errors='replace')}")


def stop(procs, timeout=10):
    """Terminates the processes, newest first; kills what does not end within `timeout` s."""
    for p in reversed(procs):
        p.terminate()
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.kill()


def main():
    build, store, out = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
    work = Path(tempfile.mkdtemp(prefix="gvx-stack-"))
    procs = []
    try:
        root = work / "stores"
        root.mkdir()
        served = root / f"{VOLUME}.gvx"
        try:  # the brick store serves regular files only
            os.link(store.resolve(), served)
        except OSError:
            shutil.copy(store, served)
        bs, bs_port = start([build / "gvx-brickstore", "--root", root, "--listen", "127.0.0.1:0"],
                            work / "brickstore.log")
        procs.append(bs)
        rn, rn_port = start([build / "gvx-render", "--brickstore", f"127.0.0.1:{bs_port}",
                             "--listen", "127.0.0.1:0", "--device", "auto"], work / "render.log")
        procs.append(rn)
        print(f"brick store on 127.0.0.1:{bs_port}, render node on 127.0.0.1:{rn_port}")
        t = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "gvx_client", "snap", "--render",
                            f"127.0.0.1:{rn_port}", "--volume", VOLUME, "-o", out, "--size",
                            "512x512", "--view", "anterior", "--mode", "dvr", "--preset",
                            "ct-bone"], timeout=300)
        if r.returncode != 0:  # the servers' logs say why; they go with the folder below
            for name in ("brickstore.log", "render.log"):
                print(f"--- {name}\n{(work / name).read_text(errors='replace')}", file=sys.stderr)
            raise SystemExit(f"run_stack.py: rendering {store} through the services failed "
                             f"(exit {r.returncode}); the servers' logs are above")
        print(f"rendered {out} through the services in {time.monotonic() - t:.2f} s")
    finally:
        stop(procs)
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
