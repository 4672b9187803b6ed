"""Stress: SIGINT, SIGTERM and SIGKILL at random moments never leave a dead-end run folder.

Each trial starts ``fluxpilot train`` in a fresh process, sends one signal after a random
delay (from the end of the interpreter's own start-up, measured first, to past the end of the
training, so that it lands in imports, the numba warm-up, batches, checkpoint and run.json
writes, and the final files; a signal inside the interpreter's start-up, before any
fluxpilot code runs, is beyond any program's reach),
and then continues the folder the way a user would: ``--resume`` (every odd trial) or the
same command again (every even one); when the one refuses (nothing to resume; a complete
folder that a plain rerun will not overwrite), the other must succeed. A trial passes when

* the signalled process printed no traceback (SIGINT/SIGTERM: exit status 0, 130 or 143),
* the continuation exits 0 without a traceback, and
* the finished q_table.npz and learning_curve.npz are bit-identical to an uninterrupted
  training with the same settings.

It also runs two ``--force`` trainings into one folder at once (``--pairs``): one must be
refused by the folder's lock, and the folder must load as the other's complete run.

    python benchmarks/bench_interrupts.py [--trials 10] [--seed 0] [--max-delay S]

Prints one line per trial and a summary per signal; exits 1 if any trial failed.
"""

from __future__ import annotations

import argparse
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fluxpilot.cli import argtypes

TRAIN = ["train", "--reward", "kl", "--episodes", "20000", "--batch", "1000",
         "--checkpoint-every", "2000", "--epsilon-decay", "0.9998", "--seed", "5", "--quiet"]


def _cli(args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fluxpilot", *map(str, args)],
                          capture_output=True, text=True, timeout=300, **kw)


def _arrays(folder: Path) -> tuple[bytes, bytes]:
    import numpy as np

    q = np.load(folder / "q_table.npz")["q"]
    r = np.load(folder / "learning_curve.npz")["returns"]
    return q.tobytes(), r.tobytes()


def _trial(folder: Path, sig: signal.Signals, delay: float, resume: bool,
           reference: tuple[bytes, bytes]) -> tuple[bool, str]:
    p = subprocess.Popen([sys.executable, "-m", "fluxpilot", *TRAIN, "--out", str(folder)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(delay)
    p.send_signal(sig)
    _, err = p.communicate(timeout=300)
    if "Traceback" in err:
        return False, f"traceback after {sig.name}: {err.strip()[-300:]}"
    if sig != signal.SIGKILL and p.returncode not in (0, 130, 143):
        return False, f"exit {p.returncode} after {sig.name}: {err.strip()[-200:]}"
    first = p.returncode
    resume_cmd = ["train", "--resume", "--out", folder, "--quiet"]
    rerun_cmd = [*TRAIN, "--out", folder]
    how = "resume" if resume else "rerun"
    r = _cli(resume_cmd if resume else rerun_cmd)
    if r.returncode == 2 and "Traceback" not in r.stderr:
        why = r.stderr.strip().split(": ")[-1][:40]
        how = f"{how} refused ({why}...), {'rerun' if resume else 'resume'}"
        r = _cli(rerun_cmd if resume else resume_cmd)
    if r.returncode != 0 or "Traceback" in r.stderr:
        return False, f"{how} failed (exit {r.returncode}): {r.stderr.strip()[-300:]}"
    if _arrays(folder) != reference:
        return False, f"{how}: the table or learning curve differs from an uninterrupted run"
    return True, f"exit {first}, then {how}: bit-identical"


def _pair(folder: Path) -> tuple[bool, str]:
    cmd = [sys.executable, "-m", "fluxpilot", *TRAIN, "--force", "--out", str(folder)]
    a = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    b = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    (_, ea), (_, eb) = a.communicate(timeout=300), b.communicate(timeout=300)
    codes = sorted([a.returncode, b.returncode])
    locked = "another fluxpilot process" in ea + eb
    if "Traceback" in ea + eb:
        return False, "traceback"
    if codes == [0, 0]:  # they did not overlap: the second one simply ran after the first
        pass
    elif codes != [0, 2] or not locked:
        return False, f"exit statuses {codes}: {(ea + eb).strip()[-300:]}"
    r = _cli(["policy", folder, "--start", "upwind", "--json"])
    if r.returncode != 0:
        return False, f"the folder does not load: {r.stderr.strip()}"
    return True, "one refused by the lock, the folder is the other's" if locked else \
        "no overlap (both finished in turn)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=argtypes.non_negative_int, default=10,
                    help="trials per signal (default 10)")
    ap.add_argument("--pairs", type=argtypes.non_negative_int, default=3,
                    help="concurrent --force pairs (default 3)")
    ap.add_argument("--seed", type=argtypes.seed, default=0)
    ap.add_argument("--max-delay", type=argtypes.positive_float, default=None,
                    help="latest signal, s after the start (default: 1.1 x the reference "
                    "training's process time, so that some land in its last writes)")
    args = ap.parse_args()
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        # started in the background (nohup, `cmd &` in a script): the trainings would inherit
        # SIGINT as ignored and finish as if no signal came; they get the default back
        signal.signal(signal.SIGINT, signal.default_int_handler)
    rnd = random.Random(args.seed)
    failures = 0
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        r = _cli([*TRAIN, "--out", tmp / "reference"])
        if r.returncode != 0:
            raise SystemExit(f"reference training failed: {r.stderr}")
        reference = _arrays(tmp / "reference")
        wall = time.perf_counter() - t0
        max_delay = args.max_delay or 1.1 * wall
        print(f"reference training: {wall:.1f} s (process included); signals up to "
              f"{max_delay:.1f} s")
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import os, abc"], check=True)
        startup = time.perf_counter() - t0
        print(f"interpreter start-up: {startup * 1000:.0f} ms (signals from then on)")
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            passed = 0
            for i in range(args.trials):
                delay = rnd.uniform(startup, max_delay)
                ok, what = _trial(tmp / f"{sig.name}-{i}", sig, delay, resume=i % 2 == 1,
                                  reference=reference)
                passed += ok
                failures += not ok
                print(f"{sig.name:>7} trial {i:2d} at {delay:4.2f} s: "
                      f"{'ok  ' if ok else 'FAIL'} {what}", flush=True)
            print(f"{sig.name}: {passed}/{args.trials} trials continued to a bit-identical run")
        for i in range(args.pairs):
            ok, what = _pair(tmp / f"pair-{i}")
            failures += not ok
            print(f"two --force runs into one folder, pair {i}: {'ok  ' if ok else 'FAIL'} {what}")
    print(f"{failures} failure(s)")
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
