"""`make run`, second half: the whole stack on loopback. Starts gvx-brickstore over a folder of
stores and a render node (GPU when present, else CPU), renders one converged image through the
services with `python -m gvx_client snap`, prints what happened, and stops both servers.

    python tests/run_stack.py BUILD_DIR STORE.gvx OUT.png
"""

import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def start(argv, log):
    f = open(log, "wb")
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
        try:  # the brick store serves regular files only
            os.link(store.resolve(), root / store.name)
        except OSError:
            shutil.copy(store, root / store.name)
        bs, bs_port = start([build / "gvx-brickstore", "--root", root, "--listen", "127.0.0.1:0"],
                            work / "brickstore.log")
        procs.append(bs)
        rn, rn_port = start([build / "gvx-render", "--brickstore", f"127.0.0.1:{bs_port}",
                             "--listen", "127.0.0.1:0", "--device", "auto"], work / "render.log")
        procs.append(rn)
        print(f"brick store on 127.0.0.1:{bs_port}, render node on 127.0.0.1:{rn_port}")
        t = time.monotonic()
        subprocess.run([sys.executable, "-m", "gvx_client", "snap", "--render", f"127.0.0.1:{rn_port}",
                        "--volume", store.stem, "-o", out, "--size", "512x512", "--view", "anterior",
                        "--mode", "dvr", "--preset", "ct-bone"], check=True, timeout=300)
        print(f"rendered {out} through the services in {time.monotonic() - t:.2f} s")
    finally:
        stop(procs)
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
