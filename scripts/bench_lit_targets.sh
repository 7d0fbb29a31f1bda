#!/usr/bin/env bash
# Issue 14's lit targets, two binaries side by side in one run (docs/PERFORMANCE-14-SWEEP.md):
# the protein (examples/adk.toml, both lights), the 1M half-opaque cloud at 9 samples per
# pixel and the 1M one-light cloud at 1920x1080, each rendered A B B A so that a drift of
# the machine's load shows as a difference between the two runs of one binary.
#
#   scripts/bench_lit_targets.sh A_KUGEL B_KUGEL [DIR]
#
# A_KUGEL and B_KUGEL are `kugel` binaries (build each commit with
# `cargo build --release -p kugel-coordinator` and copy target/release/kugel aside). The
# generated clouds (about 100 MB of CSV) go to DIR, target/bench-lit by default, and are
# kept for the next run. Each line: binary, "rendered in" seconds, wall and user seconds of
# the whole command, the largest error bound, the image's hash.
set -euo pipefail
cd "$(dirname "$0")/.."
if [[ $# -lt 2 ]]; then
    echo "usage: $0 A_KUGEL B_KUGEL [DIR]" >&2
    exit 2
fi
a=$(realpath "$1")
b=$(realpath "$2")
dir=${3:-target/bench-lit}
mkdir -p "$dir"
dir=$(realpath "$dir")
if [[ ! -x /usr/bin/time ]]; then
    echo "$0: needs GNU time at /usr/bin/time (the user seconds of each render)" >&2
    exit 2
fi
for bin in "$a" "$b"; do
    [[ -x "$bin" ]] || { echo "$0: $bin is not an executable kugel binary" >&2; exit 2; }
done

# The scenes, generated once by B (the generators are deterministic and unchanged since
# issue 14 was filed).
if [[ ! -f "$dir/mixed9.toml" ]]; then
    "$b" bench scene mixed --count 1000000 --size 640x480 --particles "$dir/mixed.csv" \
        | sed -e 's/^samples_per_axis = .*/samples_per_axis = 3/' > "$dir/mixed9.toml"
fi
if [[ ! -f "$dir/perf-1m.toml" ]]; then
    "$b" bench scene perf --count 1000000 --lights 1 --size 1920x1080 \
        --particles "$dir/perf-1m.csv" > "$dir/perf-1m.toml"
fi
adk=$(realpath examples/adk.toml)

run() { # label binary scene
    local out
    out=$({ /usr/bin/time -f "TIME %e %U" "$2" render --in-process "$3" -o "$dir/out.exr" --no-png; } 2>&1) || {
        echo "$1: the render failed:" >&2
        echo "$out" >&2
        exit 1
    }
    local rendered wall_user bound image
    rendered=$(grep -o 'rendered [0-9x]* in [0-9.]* s' <<< "$out" | head -1)
    wall_user=$(grep '^TIME' <<< "$out" | cut -d' ' -f2-)
    bound=$(grep -o 'max error bound [^ ]*' <<< "$out" | head -1)
    image=$(grep -o 'image [0-9a-f]\{16\}' <<< "$out" | head -1)
    echo "$1  $rendered | wall, user s: $wall_user | $bound | $image"
}

for scene in "$adk" "$dir/mixed9.toml" "$dir/perf-1m.toml"; do
    echo "== $(basename "$scene")  (load average $(cut -d' ' -f1-3 /proc/loadavg))"
    run A "$a" "$scene"
    run B "$b" "$scene"
    run B "$b" "$scene"
    run A "$a" "$scene"
done
