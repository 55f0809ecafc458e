#!/usr/bin/env bash
# Set up (once) and enter the project's environment, then run the given command in it.
#
#   bash scripts/env.sh python scripts/run_demo.py     # the closed-loop demo
#   bash scripts/env.sh python -m pytest               # the test suite
#
# Creates .venv at the repository root, installs the pinned dependencies from constraints.txt
# and both packages, and reinstalls only what changed since the last run.
# Every ROS process it starts stays on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST)
# and, unless ROS_DOMAIN_ID is already set, on a domain of its own.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv="$root/.venv"
python=${PYTHON:-python3}

if [ ! -x "$venv/bin/python" ]; then
  echo "[env] creating $venv" >&2
  "$python" -m venv "$venv"
fi
pip=("$venv/bin/python" -m pip --disable-pip-version-check -q)
# pip, without the noise of this machine's local mirror warnings; keeps pip's exit status.
pipq() { "${pip[@]}" "$@" 2>&1 | { grep -v "^WARNING: Location" || true; }; return "${PIPESTATUS[0]}"; }

# A lock keeps concurrent invocations from installing at once.
exec 9>"$venv/.install-lock"
flock 9

# Dependencies: reinstall when constraints.txt or requirements change.
deps_stamp="$venv/.deps-stamp"
deps_hash=$(cat "$root/constraints.txt" "$root/requirements.txt" | sha256sum | cut -d' ' -f1)
if [ "$(cat "$deps_stamp" 2>/dev/null)" != "$deps_hash" ]; then
  echo "[env] installing dependencies (constraints.txt)" >&2
  pipq install -c "$root/constraints.txt" -r "$root/requirements.txt"
  echo "$deps_hash" > "$deps_stamp"
fi

# Our packages, installed as a user's pip install would (data files and executables in
# share/<pkg> and lib/<pkg>, which an editable install does not provide); reinstalled only when
# a file of theirs changed.
pkg_stamp="$venv/.pkg-stamp"
pkg_hash=$(cd "$root" && find ibvs_ilqg_ros ibvs_sim_ros \( -name build -o -name '*.egg-info' \
  -o -name __pycache__ \) -prune -o -type f -print | sort | while read -r f; do echo "$f"; cat "$f"; done \
  | sha256sum | cut -d' ' -f1)
if [ "$(cat "$pkg_stamp" 2>/dev/null)" != "$pkg_hash" ]; then
  echo "[env] installing ibvs_ilqg_ros and ibvs_sim_ros" >&2
  rm -rf "$root"/ibvs_*/build "$root"/ibvs_*/*.egg-info  # no stale modules from an earlier build
  # build the wheels first, then swap them in: the window in which a running process could
  # miss a module is the few hundred milliseconds of installing two small wheels
  wheels=$(mktemp -d)
  pipq wheel --no-deps --no-build-isolation -w "$wheels" "$root/ibvs_ilqg_ros" "$root/ibvs_sim_ros"
  pipq install --no-deps --force-reinstall "$wheels"/*.whl
  rm -rf "$wheels" "$root"/ibvs_*/build "$root"/ibvs_*/*.egg-info
  echo "$pkg_hash" > "$pkg_stamp"
fi
flock -u 9
exec 9>&-  # the command run below does not inherit the lock

export VIRTUAL_ENV="$venv"
export PATH="$venv/bin:$PATH"
export AMENT_PREFIX_PATH="$venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export RMW_IMPLEMENTATION=${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-$(( ($$ % 100) + 1 ))}
export PYTHONUNBUFFERED=1
cd "$root"
[ "$#" -gt 0 ] || set -- bash
exec "$@"
