#!/usr/bin/env bash
# Builds the crowdnav-py wheel (maturin, abi3), installs it with its test dependencies into a
# virtual environment and runs the Python tests. Called by .ci/run; runs from any directory.
#
#   python/ci.sh            # or CROWDNAV_PY_PROFILE=dev python/ci.sh
#
# With the dev profile (what .ci/run uses, after `cargo test --workspace`) the wheel is built with
# the `workspace-features` feature (python/Cargo.toml), so that cargo reuses the test build's
# dependencies and compiles only pyo3, numpy and the extension. The script prints what it compiled.
#
# Environment: PYTHON (interpreter for the venv, default python3), CROWDNAV_DATA_DIR (the
# directory holding hbs.csv; .ci/run sets it), CARGO_TARGET_DIR (default ./target: the wheel
# reuses the workspace's build cache), CROWDNAV_PY_VENV (default $target/crowdnav-py-venv),
# CROWDNAV_PY_PROFILE (cargo profile of the wheel, default release).
set -euo pipefail
cd "$(dirname "$0")/.."
python="${PYTHON:-python3}"
target="${CARGO_TARGET_DIR:-$PWD/target}"
venv="${CROWDNAV_PY_VENV:-$target/crowdnav-py-venv}"
profile="${CROWDNAV_PY_PROFILE:-release}"
wheels="$target/crowdnav-py-wheels"

if ! "$python" -c 'import sys, venv; sys.exit(sys.version_info < (3, 9))' 2>/dev/null; then
    echo "crowdnav-py: needs Python >= 3.9 with the venv module (set PYTHON=...)" >&2
    exit 1
fi
start=$SECONDS
[ -x "$venv/bin/python" ] || "$python" -m venv "$venv"
"$venv/bin/python" -m pip install --quiet "maturin>=1.16,<2" "gymnasium>=1.0,<2" "numpy>=1.21" "pytest>=7"
features=()
if [ "$profile" = dev ]; then features=(--features workspace-features); fi
rm -rf "$wheels"
log="$target/crowdnav-py-build.log"
if ! "$venv/bin/maturin" build --profile "$profile" "${features[@]}" --manifest-path python/Cargo.toml \
    --interpreter "$venv/bin/python" --out "$wheels" >"$log" 2>&1; then
    cat "$log" >&2
    exit 1
fi
compiled=$(sed -n 's/^ *Compiling \([^ ]*\) .*/\1/p' "$log" | tr '\n' ' ')
echo "crowdnav-py: the $profile build compiled $(wc -w <<<"$compiled") crates: $compiled"
"$venv/bin/python" -m pip install --quiet --force-reinstall --no-deps "$wheels"/crowdnav_py-*.whl
echo "crowdnav-py: wheel built and installed in $((SECONDS - start)) s"
# From the repository root, so that python/crowdnav_py (the sources, without the compiled
# extension) cannot shadow the installed package.
"$venv/bin/python" -m pytest -q -p no:cacheprovider python/tests
echo "crowdnav-py: done in $((SECONDS - start)) s"
