#!/usr/bin/env python3
"""Who holds a real-time task off its CPU during hot-swaps: an ftrace attribution.

Runs `bench/swap` (release build) with the kernel's scheduler and system-call trace points
on, then, for every wake-up of a SCHED_FIFO task (the plant, the chain's stages, their
deadline threads), measures the time until it ran and names what ran instead: the task, and
the system call it was in (or "user/irq" when it was in none). A long delay behind a
SCHED_OTHER task is kernel work that this kernel (no full preemption) does not preempt; a long
delay behind the idle task is the host not running the vCPU. Delays are split into those
inside the swap windows and those outside, per CPU.

    sudo python3 bench/ftrace-swap.py [--threshold-us 100] [-- <swap bench arguments>]

Needs root (tracefs) and a quiet machine; it prints figures and asserts nothing.
"""
import argparse
import collections
import json
import os
import re
import subprocess
import sys

T = "/sys/kernel/tracing"
SYSCALLS = {0: "read", 1: "write", 3: "close", 9: "mmap", 10: "mprotect", 11: "munmap", 56: "clone",
            59: "execve", 61: "wait4", 74: "fsync", 75: "fdatasync", 82: "rename", 83: "mkdir",
            87: "unlink", 151: "mlockall", 152: "munlockall", 202: "futex", 228: "clock_gettime",
            230: "clock_nanosleep", 231: "exit_group", 257: "openat", 262: "newfstatat", 263: "unlinkat",
            325: "mlock2", 435: "clone3"}
LINE = re.compile(r"^\s*(.+?)-(\d+)\s+\[(\d+)\]\s+\S+\s+(\d+\.\d+): (\w+): (.*)$")


def w(path, text):
    with open(os.path.join(T, path), "w") as f:
        f.write(text)


def trace(bench_args):
    if not os.path.isdir(os.path.join(T, "events")):
        subprocess.run(["mount", "-t", "tracefs", "nodev", T], check=True)
    w("tracing_on", "0")
    w("trace", "")
    w("trace_clock", "mono")  # CLOCK_MONOTONIC: the pipeline's own clock
    w("buffer_size_kb", "262144")
    w("set_event", "sched:sched_switch\nsched:sched_wakeup\nraw_syscalls:sys_enter\nraw_syscalls:sys_exit\n")
    w("tracing_on", "1")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run([os.path.join(root, "target/release/swap")] + bench_args, cwd=root,
                         capture_output=True, text=True)
    w("tracing_on", "0")
    sys.stdout.write(out.stdout)
    m = re.search(r"run folder (\S+)", out.stdout)
    if not m:
        sys.exit("ftrace-swap: the bench printed no run folder")
    with open(os.path.join(T, "trace")) as f:
        text = f.read()
    w("set_event", "")
    w("trace", "")
    return m.group(1), text


def windows(run):
    r = json.load(open(os.path.join(run, "report.json")))
    t0, p = r["t0_ns"] / 1e9, r["period_ns"] / 1e9
    return [(t0 + s["start_cycle"] * p, t0 + s["end_cycle"] * p) for s in r["swaps"]]


def attribute(text, wins, threshold_us):
    insys = {}
    pending = {}
    found = collections.defaultdict(list)
    for line in text.splitlines():
        m = LINE.match(line)
        if not m:
            continue
        comm, pid, cpu, t, ev, rest = m.groups()
        t = float(t)
        if ev == "sys_enter":
            insys[pid] = int(re.search(r"NR (\d+)", rest).group(1))
        elif ev == "sys_exit":
            insys.pop(pid, None)
        elif ev == "sched_wakeup":
            d = dict(x.split("=", 1) for x in rest.split() if "=" in x)
            if int(d["prio"]) < 100:
                pending[d["pid"]] = t
        elif ev == "sched_switch":
            d = dict(x.split("=", 1) for x in rest.replace("==> ", "").split() if "=" in x)
            woke = pending.pop(d["next_pid"], None)
            if woke is None or int(d["prev_prio"]) < 100:
                continue  # waited behind a real-time task of higher priority: the design
            lat = (t - woke) * 1e6
            if lat < threshold_us:
                continue
            nr = insys.get(d["prev_pid"])
            who = re.sub(r"\d+", "N", d["prev_comm"])
            what = "idle (host)" if d["prev_pid"] == "0" else SYSCALLS.get(nr, f"syscall {nr}") if nr is not None else "user/irq"
            inside = any(a <= woke < b for a, b in wins)
            found[(int(cpu), inside, who, what)].append(lat)
    return found


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threshold-us", type=float, default=100.0)
    ap.add_argument("--keep", metavar="FILE", help="also write the raw trace to FILE")
    ap.add_argument("bench", nargs="*", default=["--series", "idle"])
    a = ap.parse_args()
    run, text = trace(a.bench)
    if a.keep:
        with open(a.keep, "w") as f:
            f.write(text)
    wins = windows(run)
    inside_s = sum(b - a for a, b in wins)
    found = attribute(text, wins, a.threshold_us)
    print(f"\nreal-time wake-ups delayed > {a.threshold_us:.0f} µs behind a non-real-time task "
          f"(swap windows: {inside_s:.1f} s of the run):")
    print(f"  {'cpu':>3} {'where':<8} {'what ran instead':<26} {'in':<14} {'count':>5} {'max µs':>7}")
    for (cpu, inside, who, what), v in sorted(found.items(), key=lambda kv: (kv[0][0], -len(kv[1]))):
        print(f"  {cpu:>3} {'window' if inside else 'outside':<8} {who:<26} {what:<14} {len(v):>5} {max(v):>7.0f}")


if __name__ == "__main__":
    main()
