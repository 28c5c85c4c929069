#!/usr/bin/env bash
# The package as a user installs it (a wheel, not the checkout): build it, install it in a fresh virtual
# environment outside the checkout, and run a tiny chain there (data build, label, train, eval).
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(mktemp -d)
trap 'rm -rf "$root"' EXIT
python -m pip wheel -q --no-deps -w "$root/dist" .
python3 -m venv "$root/venv"
"$root/venv/bin/python" -m pip install -q torch==2.13.0
"$root/venv/bin/python" -m pip install -q "$root"/dist/navcmpo-*.whl
cd "$root"  # nothing of the checkout on the path
nav="$root/venv/bin/navcmpo"
"$nav" data build --preset tiny --out run/episodes.zarr --scenes cluttered-easy --num-scenes 1 --episodes-per-scene 2
"$nav" data label run/episodes.zarr --preset tiny --no-progress
"$nav" train stage1 --method navcmp --preset tiny --data run/episodes.zarr --out run/ckpt --iters 2
"$nav" eval --preset tiny --policy run/ckpt --scene cluttered-easy --episodes 1 --out run/eval.h5
test -f run/eval.json
echo "wheel smoke: the installed package ran build, label, train and eval"
