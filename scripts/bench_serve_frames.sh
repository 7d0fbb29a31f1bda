#!/usr/bin/env bash
# Frames/s of an animation through `kugel serve --frames` and two workers, against
# one-frame renders of some of its frames (docs/PERFORMANCE.md, "Animations").
#
#   cargo run --release -p kugel-coordinator --example anim_dump -- DIR 1000000 100
#   scripts/bench_serve_frames.sh DIR FRAMES [STILL_FRAME ...]
#
# The scene is DIR/anim.toml at 160x120 without its light (the closed form renders, so
# the per-frame costs show). Each worker has one thread (two cores).
set -euo pipefail
dir=$1; frames=$2; shift 2
bin=${KUGEL_BIN:-target/release}
export KUGEL_TOKEN=${KUGEL_TOKEN:-$(head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n')}
scene=$dir/bench.toml
sed -e 's/^width = .*/width = 160/' -e 's/^height = .*/height = 120/' "$dir/anim.toml" \
  | awk '/^\[\[light\]\]/{skip=1; next} /^\[/{skip=0} !skip' > "$scene"
out=$dir/out; rm -rf "$out"; mkdir -p "$out"
port=$((7000 + RANDOM % 1000))
t0=$(date +%s.%N)
"$bin/kugel" serve "$scene" --frames "0..$((frames - 1))" -o "$out/f_####.exr" --no-journal --no-png \
  --listen 127.0.0.1:$port > "$out/serve.out" 2> "$out/serve.err" &
coord=$!
# Planning scans every frame first; the workers connect once the coordinator listens.
until grep -q "listening on" "$out/serve.out" 2>/dev/null; do sleep 0.5; done
t_plan=$(date +%s.%N)
for i in 2 3; do
  "$bin/kugel-worker" --connect 127.0.0.1:$port --threads 1 --source-addr 127.0.0.$i 2> "$out/worker$i.err" &
done
wait $coord
t1=$(date +%s.%N)
wait
grep -E "^animation|^wrote" "$out/serve.err"
echo "serve --frames 0..$((frames - 1)): $(echo "$t1 - $t0" | bc) s wall ($(echo "$t_plan - $t0" | bc) s to listen), $(echo "$frames / ($t1 - $t0)" | bc -l | cut -c1-6) frames/s"
echo "frame loads per worker: $(grep -c 'frame prepared' "$out/worker2.err"), $(grep -c 'frame prepared' "$out/worker3.err")"
for f in "$@"; do
  still=$dir/still$f.toml
  sed "/^\[\[particles\]\]/a frame = $f" "$scene" > "$still"
  s0=$(date +%s.%N)
  "$bin/kugel" render "$still" --workers 2 --threads 1 -o "$out/still$f.exr" --no-png 2> "$out/still$f.err"
  s1=$(date +%s.%N)
  echo "one-frame render of frame $f (2 local workers): $(echo "$s1 - $s0" | bc) s; EXR identical: $(cmp -s "$out/still$f.exr" "$(printf "$out/f_%04d.exr" "$f")" && echo yes || echo NO)"
done
