"""The node's CPU while lazy mode idles under six camera streams (issue 26, item 7).

    .venv/bin/python scripts/lazy_idle_cpu.py [--seconds 20] [--rate 12] [--scale 1.0] [--lazy true] [--shm]

Starts `osp load`'s camera rig (six 1600x900 JPEG streams at --rate with CameraInfo and
/tf_static, each camera at its nuScenes firing offset) and the occupancy node with
`lazy: true` and no cloud subscriber, waits until the node has been up for --warmup seconds,
then prints the node's CPU (user + system, cores) over --seconds, and what the rig itself
took for comparison. Nothing subscribes to the cloud and no query comes: the node idles.
"""

from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from osp_ros.tools.load_rig import write_frames  # noqa: E402
from osp_ros.tools.load_test import cpu_seconds  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--warmup", type=float, default=15.0, help="seconds after the node starts, before measuring")
    ap.add_argument("--rate", type=float, default=12.0)
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--lazy", default="true")
    ap.add_argument("--shm", action="store_true", help="Fast DDS shared-memory profile (config/fastdds_shm.xml)")
    args = ap.parse_args()
    from osp_model.rig import CAMERA_NAMES
    from osp_ros.topics import preset_remaps, remap_args

    domain = random.Random(os.getpid() ^ time.time_ns()).randint(150, 230)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
    if args.shm:
        env["FASTDDS_DEFAULT_PROFILES_FILE"] = str(REPO / "config" / "fastdds_shm.xml")
    procs: list[subprocess.Popen] = []
    with tempfile.TemporaryDirectory(prefix="osp-idle-") as tmp_s:
        tmp = Path(tmp_s)
        write_frames(tmp, args.scale, 0)
        (tmp / "go").write_text("")
        try:
            rig = subprocess.Popen(
                [sys.executable, "-m", "osp_ros.tools.load_rig", str(tmp), str(args.rate), str(tmp / "go")],
                env=env,
                cwd=REPO,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.STDOUT,
            )
            procs.append(rig)
            cmd = [sys.executable, "-m", "osp_ros.occupancy_node", "--ros-args", "--params-file"]
            cmd += [str(REPO / "config" / "osp.params.yaml"), "-p", f"lazy:={args.lazy}", "-p", "model.threads:=2"]
            cmd += remap_args(preset_remaps("nuscenes", list(CAMERA_NAMES)))
            log = open(tmp / "node.log", "w")  # noqa: SIM115
            node = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
            procs.append(node)
            time.sleep(args.warmup)
            if node.poll() is not None:
                print((tmp / "node.log").read_text()[-2000:], file=sys.stderr)
                return 1
            n0, r0, t0 = cpu_seconds(node.pid), cpu_seconds(rig.pid), time.monotonic()
            time.sleep(args.seconds)
            n1, r1, t1 = cpu_seconds(node.pid), cpu_seconds(rig.pid), time.monotonic()
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
    wall = t1 - t0
    w, h = int(1600 * args.scale), int(900 * args.scale)
    print(
        f"lazy={args.lazy}, {'shm' if args.shm else 'udp'}, six {w}x{h} JPEG streams at {args.rate:g} Hz, "
        f"no cloud subscriber, {wall:.1f} s: "
        f"node {(n1 - n0) / wall:.3f} cores, camera rig {(r1 - r0) / wall:.3f} cores"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
