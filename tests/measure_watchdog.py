"""The stale-/lowstate safety stop of yahmp_deploy.py under CPU load, measured: the real control loop (a random
policy at 50 Hz, the watchdog thread, SCHED_FIFO as in the ROS modes) against a fake robot whose LowState stream
(500 Hz, from a nice -10 thread that packs and CRC-checks each message like RosRobot's DDS callback) stops at
a random time in the policy phase. Per trial: the time from the last state to the first damping command written. With --stress, one
spinning process per core runs meanwhile (on top of whatever else loads the machine).

    python tests/measure_watchdog.py --trials 200 --stress     # one JSON line: n, p50, p99, max (ms), priority
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import yahmp_deploy as D  # noqa: E402


class FakeRosRobot:
    """RosRobot's interface without ROS: a feeder thread stamps a fresh LowState every 2 ms (packing and CRC-ing a
    full message each time, the callback's work) until `stop_at` s after the loop's first read, and marks the
    messages bad from `bad_from`; no message comes in the `gap` (from, to) s; read/write/last_state_time/bad_crc_run/
    n_bad_crc as RosRobot."""

    def __init__(self, clip: Path, stop_at=np.inf, bad_from=np.inf, msg=None, gap=(np.inf, np.inf)):
        c = np.load(clip)
        self.q = c["joint_pos"][0].astype(np.float32)
        self.quat = c["body_quat_w"][0, 0].astype(np.float32)
        self.msg = msg
        self.t0, self.t_stop = None, None  # the loop's first read, the end of the stream
        self.stop_at, self.bad_from, self.gap = stop_at, bad_from, gap
        self.t_last, self.n_bad_crc, self.bad_crc_run, self.writes = -np.inf, 0, 0, []
        self.lock = threading.Lock()
        self.running = True
        threading.Thread(target=self._feed, daemon=True).start()

    def _feed(self):
        try:  # like RosRobot's DDS callback thread: not real-time, nice -10 (yahmp_deploy.middleware_priority)
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            os.setpriority(os.PRIO_PROCESS, 0, -10)
        except (AttributeError, OSError):
            pass
        while self.running:
            now = time.monotonic()
            rel = now - self.t0 if self.t0 is not None else -1.0
            if rel >= self.stop_at:
                self.t_stop = now
                break
            if self.gap[0] <= rel < self.gap[1]:
                time.sleep(0.002)
                continue
            if self.msg is not None:
                D.lowstate_crc(D.lowstate_raw(self.msg))
            with self.lock:
                if rel >= self.bad_from:
                    self.n_bad_crc += 1
                    self.bad_crc_run += 1
                else:
                    self.t_last, self.bad_crc_run = now, 0
            time.sleep(0.002)

    def last_state_time(self):
        with self.lock:
            return self.t_last

    def read(self):
        with self.lock:
            t = self.t_last
            self.t0 = time.monotonic() if self.t0 is None else self.t0
        if not np.isfinite(t):
            return None
        return {"t": t, "quat": self.quat, "gyro": np.zeros(3, np.float32), "q": self.q,
                "dq": np.zeros(29, np.float32), "tau_est": np.zeros(29, np.float32), "mode_machine": 5,
                "remote": np.zeros(40, np.uint8), "tick": 0}

    def write(self, cmd):
        self.writes.append((time.monotonic(), float(cmd["kp"][0])))

    def close(self):
        self.running = False


def cpu_stress(n: int) -> list:
    """n processes spinning at normal priority (a compile, a browser)."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def measure(trials: int, stress: bool, rt_priority: int = 80, seed: int = 0) -> dict:
    from test_deploy import make_checkpoint, synthetic_clip
    from test_reliability import hand_built_lowstate
    tmp = Path(tempfile.mkdtemp(prefix="yahmp-watchdog-"))
    clip, ckpt = synthetic_clip(tmp / "clip.npz", n=100), make_checkpoint(tmp / "random.pt")
    procs = cpu_stress(os.cpu_count() or 1) if stress else []  # first: a child would inherit SCHED_FIFO
    priority = D.realtime_priority(rt_priority, "measure")  # as the ROS modes do; threads started later inherit
    rng = np.random.default_rng(seed)
    ages, early = [], 0
    try:
        for _ in range(trials):
            robot = FakeRosRobot(clip, stop_at=0.15 + rng.uniform(0.0, 0.1), msg=hand_built_lowstate())
            args = D.Args(ckpt=str(ckpt), motion=(str(clip),), autostart=True, pre_damping_s=0.02, approach_s=0.02,
                          max_tilt_deg=180, limit_margin=10, exit_damping_s=0.02, wait_timeout_s=5.0, rt_priority=0)
            with open(os.devnull, "w") as null:
                out, sys.stdout = sys.stdout, null
                try:
                    D.main(args, robot=robot)
                finally:
                    sys.stdout = out
            robot.close()
            damp = [t for t, kp in robot.writes if kp == 0.0 and robot.t0 is not None and t > robot.t0 + 0.04]
            if robot.t_stop is None or damp[0] < robot.t_stop:
                early += 1  # damping while the stream still ran: a state delayed past --stale-ms (a false stop)
            else:
                ages.append((damp[0] - robot.t_last) * 1000.0)
    finally:
        for p in procs:
            p.kill()
            p.wait()
    a = np.asarray(ages)
    return {"n": len(a), "early_stops": early, "stress": stress, "cores": os.cpu_count(), "priority": priority,
            "p50_ms": round(float(np.percentile(a, 50)), 2), "p99_ms": round(float(np.percentile(a, 99)), 2),
            "max_ms": round(float(a.max()), 2), "min_ms": round(float(a.min()), 2)}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--stress", action="store_true", help="one spinning process per core meanwhile")
    ap.add_argument("--rt-priority", type=int, default=80, help="0: measure without SCHED_FIFO")
    a = ap.parse_args()
    print(json.dumps(measure(a.trials, a.stress, a.rt_priority)), flush=True)
