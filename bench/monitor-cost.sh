#!/usr/bin/env bash
# The stages' compute time with and without `backdrive monitor` attached (README, "Watching a
# running launch"): two 10 s real-time runs of the release build, side by side, the second
# with a headless monitor polling every 250 ms; prints compute p50 / p99 (µs) per stage from
# each run's report.json. Run it on a quiet host (no build running): the figures are timing.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -q -p launcher --bin backdrive
B=target/release/backdrive
OUT=${OUT:-/tmp/backdrive-monitor-cost}
rm -rf "$OUT" && mkdir -p "$OUT/without" "$OUT/with"
# the shipped launch.toml with a private ipc_root, so the monitor finds this run's launcher only
sed 's|^out_dir = "runs"|out_dir = "runs"\nipc_root = "/tmp/bdmc"|' launch.toml >"$OUT/launch.toml"
C=(--config "$OUT/launch.toml")
"$B" launch "${C[@]}" --duration 10 --out "$OUT/without" >"$OUT/without.log" 2>&1 || true
"$B" launch "${C[@]}" --duration 10 --out "$OUT/with" >"$OUT/with.log" 2>&1 &
launch=$!
sleep 1
"$B" monitor "${C[@]}" --frames 36 --interval-ms 250 >"$OUT/frames.txt" 2>"$OUT/monitor.log" || true
wait "$launch" || true
python3 - "$OUT" <<'PY'
import json, glob, sys
out = sys.argv[1]
rep = {k: json.load(open(glob.glob(f"{out}/{k}/*/report.json")[0])) for k in ("without", "with")}
print(f"{'stage':16} {'compute p50/p99 µs, without':>28} {'with a monitor':>18}")
for st in ("plant", "sensor-reader", "estimator", "controller", "actuator-writer"):
    f = lambda k: rep[k]["stages"][st]["compute_ns"]
    a, b = f("without"), f("with")
    print(f"{st:16} {a['p50']/1e3:>13.1f} / {a['p99']/1e3:<12.1f} {b['p50']/1e3:>8.1f} / {b['p99']/1e3:<8.1f}")
PY
