#!/usr/bin/env bash
# Fetch, on a machine that reaches the package registry, the wheels that benchmarks/accelerator_run.py installs on
# the accelerator machine (which reaches nothing): the package needs transformers >= 5.27 and huggingface_hub >= 2.4,
# and that machine's image (read 2026-11) holds transformers 5.17 and huggingface_hub 1.33. Pure-Python wheels plus
# regex's CPython 3.12 build (that image's python3 is 3.12), in the versions of the environment this runs in (the
# ones the test suite passes with) when it has them. Not fetched, on purpose: kernels and hf-xet (transformers and
# huggingface_hub import them only when used; together 7 MB of the 64 MiB that travel with a device call).
#
#   benchmarks/accelerator_wheels.sh [DEST]      # default DEST: .whl (ignored by git; name it in the run's carry)
set -euo pipefail
cd "$(dirname "$0")/.."
dest=${1:-.whl}
python=${PYTHON:-python3}
# name and the version to use when this environment lacks the package
packages=(
    "transformers 5.27.1" "huggingface_hub 2.7.0" "httpx2 2.18.1" "httpcore2 2.18.1" "truststore 0.10.5"
    "anyio 4.16.0" "idna 3.22" "h11 0.16.0" "regex 2026.12.10"
)
pins=()
for entry in "${packages[@]}"; do
    read -r name fallback <<<"$entry"
    version=$("$python" -c 'import importlib.metadata as m, sys; print(m.version(sys.argv[1]))' "$name" 2>/dev/null \
              || echo "$fallback")
    pins+=("$name==$version")
done
mkdir -p "$dest"
"$python" -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    --dest "$dest" "${pins[@]}"
echo "fetched into $dest: ${pins[*]}"
du -sh "$dest"
