#!/usr/bin/env bash
# The CI run as CI meets it, timed: a clean clone of HEAD beside ../shared, `.ci/run` (`make test`: the
# install, then the suite) with empty caches (a fresh XDG_CACHE_HOME for the compile cache, a fresh TMPDIR
# for inductor's own default), and the machine's load sampled every 10 s.
#   bash deploy/ci_clean_clone.sh [OUT]      (default OUT: docs/results/ci)
# Writes OUT/summary.txt (commit, CPU and its flags, seconds, pytest's closing lines, the mean CPU use) and
# OUT/ci.log (everything `.ci/run` printed; git ignores it). Run it with nothing else on the machine.
set -uo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)
OUT=$(mkdir -p "${1:-docs/results/ci}" && cd "${1:-docs/results/ci}" && pwd)
PARENT=$(dirname "$REPO")
[ -d "$PARENT/shared" ] || { echo "no ../shared beside $REPO: CI runs with it there" >&2; exit 2; }
CLONE=$(mktemp -d "$PARENT/gssc-ci.XXXXXX")  # beside ../shared, as CI's clone is
WORK=$(mktemp -d)
trap 'kill "${SAMPLER:-}" 2>/dev/null; rm -rf "$WORK" "$CLONE"' EXIT
git clone -q "$REPO" "$CLONE"
COMMIT=$(git -C "$CLONE" rev-parse --short HEAD)  # the commit run, whatever HEAD is by the end
mkdir -p "$WORK/cache" "$WORK/tmp"
( while true; do echo "$(date +%s) $(head -1 /proc/stat)"; sleep 10; done ) > "$WORK/cpu.txt" &
SAMPLER=$!
start=$(date +%s)
(
    cd "$CLONE" && env -u TORCHINDUCTOR_CACHE_DIR -u PYTEST_ADDOPTS XDG_CACHE_HOME="$WORK/cache" \
        TMPDIR="$WORK/tmp" .ci/run
) > "$OUT/ci.log" 2>&1
rc=$?
end=$(date +%s)
kill "$SAMPLER" 2>/dev/null
python3 - "$WORK/cpu.txt" "$OUT/ci.log" "$start" "$end" "$rc" "$COMMIT" > "$OUT/summary.txt" <<'EOF'
import re, sys
cpu, log, start, end, rc, commit = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5], sys.argv[6]
samples = []
prev = None
for line in open(cpu):
    f = line.split()
    t, v = int(f[0]), list(map(int, f[2:10]))
    total, idle = sum(v), v[3] + v[4]
    if prev:
        samples.append((t, total - prev[0], idle - prev[1]))
    prev = (total, idle)
flags = open("/proc/cpuinfo").read()
model = re.search(r"model name\s*:\s*(.*)", flags).group(1)
have = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if re.search(rf"\b{f}\b", flags)]
print(f"commit {commit}: .ci/run exit {rc}, {end - start} s from the clone to the end")
print(f"cpu: {model}, {len(re.findall(r'^processor', flags, re.M))} logical, flags {' '.join(have)}")
text = open(log).read()
sessions = re.findall(r"^=+ (.*? in [\d.]+s.*?) =+$", text, re.M)
for s in sessions:
    print("pytest:", s)
busy = sum(d - i for _, d, i in samples)
print(f"mean CPU use over the run: {100 * busy / max(1, sum(d for _, d, _ in samples)):.1f} % of all cores")
EOF
cat "$OUT/summary.txt"
exit "$rc"
