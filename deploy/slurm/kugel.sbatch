#!/bin/bash
# Kugel distributed render under Slurm: the coordinator runs on the first allocated node
# (where this batch script runs), one kugel-worker per node via srun. The journal lives on
# a shared file system, so a requeued job (scontrol requeue, node failure, preemption)
# resumes where it stopped and re-renders only the tiles that were not yet journalled.
#
# Submit (see README.md):
#   KUGEL_SCENE=$PWD/scene.toml KUGEL_OUT=$PWD/out.exr sbatch --nodes=4 deploy/slurm/kugel.sbatch
#
#SBATCH --job-name=kugel
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=kugel-%j.log

set -euo pipefail

: "${KUGEL_SCENE:?set KUGEL_SCENE to the scene file (on the shared file system)}"
: "${KUGEL_OUT:?set KUGEL_OUT to the output EXR path (on the shared file system)}"
KUGEL_BIN=${KUGEL_BIN:-kugel}
KUGEL_WORKER_BIN=${KUGEL_WORKER_BIN:-kugel-worker}
# The job id survives a requeue, so the same journal is found again.
KUGEL_JOURNAL=${KUGEL_JOURNAL:-$(dirname "$KUGEL_OUT")/kugel-journal-${SLURM_JOB_ID}}
KUGEL_PORT=${KUGEL_PORT:-7878}
KUGEL_TILE_SIZE=${KUGEL_TILE_SIZE:-32}
KUGEL_VERIFY_FRACTION=${KUGEL_VERIFY_FRACTION:-0}

mkdir -p "$KUGEL_JOURNAL"
# A per-job token on the shared file system, readable only by the job's user. Kept across
# a requeue (workers of the resumed job read the same file).
TOKEN_FILE=${KUGEL_TOKEN_FILE:-$KUGEL_JOURNAL/token}
if [[ ! -s "$TOKEN_FILE" ]]; then
    kugel token -o "$TOKEN_FILE"    # 256 random bits, mode 0600
fi

COORD_HOST=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
echo "kugel: job ${SLURM_JOB_ID} (restart count ${SLURM_RESTART_COUNT:-0}) coordinator on ${COORD_HOST}:${KUGEL_PORT}, journal ${KUGEL_JOURNAL}"

# Accept connections from the other nodes (the default is loopback only). With an
# existing journal of the same job, `serve --journal` resumes it.
"$KUGEL_BIN" serve "$KUGEL_SCENE" -o "$KUGEL_OUT" \
    --journal "$KUGEL_JOURNAL" \
    --listen "0.0.0.0:${KUGEL_PORT}" \
    --token-file "$TOKEN_FILE" \
    --tile-size "$KUGEL_TILE_SIZE" \
    --verify-fraction "$KUGEL_VERIFY_FRACTION" &
COORD_PID=$!

# One worker per node, using the CPUs Slurm gave the task. Workers retry the connection
# while the coordinator starts, and exit when it says the job is done.
srun --nodes="$SLURM_JOB_NUM_NODES" --ntasks-per-node=1 --kill-on-bad-exit=0 \
    "$KUGEL_WORKER_BIN" --connect "${COORD_HOST}:${KUGEL_PORT}" \
    --token-file "$TOKEN_FILE" ${SLURM_CPUS_PER_TASK:+--threads "$SLURM_CPUS_PER_TASK"} &
WORKERS_PID=$!

status=0
wait "$COORD_PID" || status=$?
if [[ $status -ne 0 ]]; then
    echo "kugel: the coordinator failed (exit $status); requeue the job to resume from ${KUGEL_JOURNAL}" >&2
    kill "$WORKERS_PID" 2>/dev/null || true
    exit "$status"
fi
wait "$WORKERS_PID" || true
echo "kugel: wrote ${KUGEL_OUT} and its manifest; check it with: $KUGEL_BIN verify ${KUGEL_OUT%.*}.manifest.json"
