#!/usr/bin/env bash
# The GPU check: the default job's field, proposals and fit on CUDA, timed stage by stage, printed
# as one table (`fitngp bench speed --device cuda`) beside the stored CPU figures of
# docs/bench/speed/speed.json. Made for a bare GPU machine with no network: a fresh copy of this
# working tree, a python3 that may or may not have torch with CUDA, no venv, fitngp not installed.
#
#   bash bench/gpu_check.sh                 # CUDA; exits 4 (and runs nothing) where torch sees no GPU
#   bash bench/gpu_check.sh --device cpu --config tests/data/speed_tiny.yaml   # the same path on CPU (the test)
#   bash bench/gpu_check.sh --prepare       # here, first: the wheels into .whl/, the scan into .gpu_check/scan
#                                           # (of config/demo.yaml, the calibrated cell, as docs/bench/speed/)
#
# Options: --device D (cuda), --config FILE (config/sim.yaml), --scan DIR (a stored scan: DIR/scan of
# an earlier `fitngp bench speed --out DIR`; default .gpu_check/scan where it exists; "sim": scan here),
# --cap S (the field's wall-clock cap, 170 s), --limit S (the whole benchmark's, 280 s), --work DIR
# (where runs go, ${TMPDIR:-/tmp}/fitngp-gpu-check), --baseline FILE (docs/bench/speed/speed.json;
# "none": no column).
#
# What it needs and where it comes from (each is checked and reported before anything runs):
# - torch, numpy, scipy, opencv, scikit-image, yaml, rich, matplotlib: the machine's python3.
# - trimesh and embreex (the fit's meshes and ray casts): where python3 lacks them, wheels in .whl/
#   (--prepare downloads them), installed with pip --no-index into $WORK/site.
# - fitngp itself: this tree, on PYTHONPATH (nothing is installed; the .venv is used where it exists).
# - the arm simulator (pinocchio, ruckig, manifold3d, shapely, mapbox_earcut): only to scan here.
#   Without them the check runs on a stored scan (.gpu_check/scan, made by --prepare and carried
#   with the tree: carry .whl and .gpu_check/scan); with neither it stops and says how to make one.
# Outputs: the table on stdout; speed.md, speed.json and gpu_check.log in $OUT when set (else $WORK).
# Exit codes: 0 done; 3 torch or a package missing; 4 CUDA asked for but not available; 5 no scan
# and no arm simulator; 124 the --limit ran out; else the benchmark's own exit code.
set -u
cd "$(dirname "$0")/.." || exit 1
ROOT=$PWD
DEVICE=cuda
CONFIG=config/sim.yaml
SCAN=
CAP=170
LIMIT=280
WORK=${TMPDIR:-/tmp}/fitngp-gpu-check
BASELINE=docs/bench/speed/speed.json
PREPARE=
PREPARE_CONFIG=config/demo.yaml
while [ $# -gt 0 ]; do
    case "$1" in
        --device) DEVICE=$2; shift 2 ;;
        --config) CONFIG=$2; PREPARE_CONFIG=$2; shift 2 ;;
        --scan) SCAN=$2; shift 2 ;;
        --cap) CAP=$2; shift 2 ;;
        --limit) LIMIT=$2; shift 2 ;;
        --work) WORK=$2; shift 2 ;;
        --baseline) BASELINE=$2; shift 2 ;;
        --prepare) PREPARE=1; shift ;;
        -h|--help) sed -n '2,28p' "$0"; exit 0 ;;
        *) echo "gpu_check: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
done
RESULTS=${OUT:-$WORK}
mkdir -p "$WORK" "$RESULTS" || exit 1
LOG=$RESULTS/gpu_check.log
: > "$LOG"
say() { echo "gpu_check: $*" | tee -a "$LOG"; }

# --- python and torch
if [ -n "${PYTHON:-}" ]; then PY=$PYTHON
elif [ -x "$ROOT/.venv/bin/python" ]; then PY=$ROOT/.venv/bin/python
else PY=python3
fi

# --- --prepare (on a machine with the package registry and the arm simulator: this project's own)
if [ -n "$PREPARE" ]; then
    rm -rf "$ROOT/.whl" && mkdir -p "$ROOT/.whl" || exit 1
    for pkg in trimesh embreex; do
        ver=$("$PY" -c "import importlib.metadata as m; print(m.version('$pkg'))") || exit 3
        "$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
            --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
            -d "$ROOT/.whl" "$pkg==$ver" >> "$LOG" 2>&1 || { say "pip download $pkg==$ver failed (see $LOG)"; exit 3; }
    done
    export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
    if [ "$PREPARE_CONFIG" = config/demo.yaml ] && [ ! -f "$ROOT/runs/calibration/hand_eye.yaml" ]; then
        "$PY" -m fitngp.cli calibrate --headless --sim --out runs/calibration >> "$LOG" 2>&1 \
            || { say "the simulated calibration failed (see $LOG)"; exit 1; }
    fi
    rm -rf "$ROOT/.gpu_check/scan"
    # the scan, then its images as lossless WebP (the same pixels, 18% smaller: it travels)
    "$PY" -c 'import sys; from pathlib import Path; from fitngp.bench.speed import make_scan, speed_config, webp_scan
from fitngp.config import load_config
root = Path(sys.argv[2]); make_scan(speed_config(load_config(sys.argv[1])), root)
a, b = webp_scan(root / "scan"); print(f"images {a / 2**20:.1f} MiB as PNG, {b / 2**20:.1f} MiB as lossless WebP")' \
        "$PREPARE_CONFIG" "$ROOT/.gpu_check/scan" 2>&1 | tee -a "$LOG"
    [ "${PIPESTATUS[0]}" -eq 0 ] || { say "the scan failed (see $LOG)"; exit 1; }
    say "prepared with $PREPARE_CONFIG: .whl ($(du -sh "$ROOT/.whl" | cut -f1)), .gpu_check/scan ($(du -sh "$ROOT/.gpu_check/scan" | cut -f1)); with the tracked tree $(
        { du -cb "$ROOT/.whl" "$ROOT/.gpu_check/scan" | tail -1 | cut -f1; git -C "$ROOT" ls-files -z | (cd "$ROOT" && xargs -0 du -cb 2>/dev/null) | grep total$ | cut -f1; } \
        | awk '{ s += $1 } END { printf "%.1f MiB", s / 1048576 }')"
    say "on the GPU machine: bash bench/gpu_check.sh, carrying .whl and .gpu_check/scan"
    exit 0
fi
say "python: $("$PY" -c 'import sys; print(sys.version.split()[0], sys.executable)' 2>&1)"
# stdout alone is read: a warning torch prints on import goes to the log
if ! TORCH=$("$PY" -c 'import torch; print(torch.__version__); print(torch.cuda.is_available())' 2>"$WORK/torch.err"); then
    cat "$WORK/torch.err" >> "$LOG"
    say "torch: NOT importable by $PY ($(tail -1 "$WORK/torch.err")); nothing run"
    exit 3
fi
cat "$WORK/torch.err" >> "$LOG"
TORCH_VERSION=$(echo "$TORCH" | sed -n 1p)
CUDA_OK=$(echo "$TORCH" | sed -n 2p)
say "torch $TORCH_VERSION: torch.cuda.is_available() = $CUDA_OK"
if [ "$CUDA_OK" = "True" ]; then
    say "GPU: $("$PY" -c 'import torch; p = torch.cuda.get_device_properties(0); print(p.name, f"{p.total_memory / 2**30:.0f} GiB")' 2>>"$LOG")"
fi
case "$DEVICE" in
    cuda*) if [ "$CUDA_OK" != "True" ]; then
               say "--device $DEVICE asked for, but this torch sees no CUDA GPU: nothing run"
               say "(a CPU-only torch build, or no driver; 'bash bench/gpu_check.sh --device cpu' runs the same path on CPU)"
               exit 4
           fi ;;
esac

# --- the packages: wheels carried in .whl/ first, then this tree
export PYTHONUNBUFFERED=1
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
if ls "$ROOT"/.whl/*.whl > /dev/null 2>&1; then
    if "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$WORK/site" \
            "$ROOT"/.whl/*.whl >> "$LOG" 2>&1; then
        export PYTHONPATH="$PYTHONPATH:$WORK/site"
        say "wheels from .whl/ installed into $WORK/site: $(cd "$ROOT/.whl" && ls ./*.whl | sed 's|^\./||' | tr '\n' ' ')"
    else
        say "wheels in .whl/ did not install (see $LOG)"
    fi
fi
MISSING=$("$PY" - <<'EOF' 2>&1
import importlib
need = {"numpy": "numpy", "scipy": "scipy", "cv2": "opencv-python-headless", "skimage": "scikit-image",
        "yaml": "pyyaml", "rich": "rich", "matplotlib": "matplotlib", "trimesh": "trimesh", "embreex": "embreex",
        "fitngp.bench.speed": "fitngp (this tree)"}
missing = []
for mod, pkg in need.items():
    try:
        importlib.import_module(mod)
    except Exception as e:
        missing.append(f"{pkg} ({type(e).__name__}: {e})")
print("; ".join(missing))
EOF
)
if [ -n "$MISSING" ]; then
    say "missing for the field and the fit: $MISSING"
    say "carry them as wheels in .whl/ (docs/bench/README.md, 'The GPU check'); nothing run"
    exit 3
fi
SIM=$("$PY" - <<'EOF' 2>&1
import importlib
missing = []
for mod in ("pinocchio", "ruckig", "manifold3d", "shapely", "mapbox_earcut"):
    try:
        importlib.import_module(mod)
    except Exception:
        missing.append(mod)
print(" ".join(missing))
EOF
)
if [ -z "$SCAN" ] && [ -d "$ROOT/.gpu_check/scan" ]; then SCAN=$ROOT/.gpu_check/scan; fi
[ "$SCAN" = sim ] && SCAN=
if [ -n "$SCAN" ]; then
    say "scan: the stored one in $SCAN (the arm simulator is not run)"
elif [ -z "$SIM" ]; then
    say "scan: the simulated cell scans here (pinocchio, ruckig, manifold3d, shapely, mapbox_earcut import)"
else
    say "scan: none stored, and the arm simulator cannot run here (missing: $SIM); nothing run"
    say "make one on a machine that has them: bash bench/gpu_check.sh --prepare (then carry .whl and .gpu_check/scan)"
    exit 5
fi

# --- the benchmark: one table
ARGS=(bench speed --config "$CONFIG" --device "$DEVICE" --out "$WORK/speed" --budget "$CAP")
[ -n "$SCAN" ] && ARGS+=(--scan "$SCAN")
[ "$BASELINE" != "none" ] && [ -f "$BASELINE" ] && ARGS+=(--baseline "$BASELINE")
say "running: fitngp ${ARGS[*]} (at most $LIMIT s)"
T0=$(date +%s)
timeout --kill-after=10 "$LIMIT" "$PY" -m fitngp.cli "${ARGS[@]}" 2>&1 | tee -a "$LOG"
RC=${PIPESTATUS[0]}
say "exit $RC after $(( $(date +%s) - T0 )) s"
if [ "$RC" -eq 0 ] && [ "$RESULTS" != "$WORK/speed" ]; then
    cp "$WORK/speed/speed.md" "$WORK/speed/speed.json" "$RESULTS/" && say "written: $RESULTS/speed.md, speed.json"
fi
[ "$RC" -eq 124 ] && say "the benchmark ran past --limit $LIMIT s and was stopped"
exit "$RC"
