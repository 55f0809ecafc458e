#!/usr/bin/env bash
# Set up (once) and enter the project's environment, then run the given command in it.
#
#   bash scripts/env.sh python scripts/run_demo.py     # the closed-loop demo
#   bash scripts/env.sh python -m pytest               # the test suite (development tools too)
#   bash scripts/env.sh --dev python scripts/bench_solver.py   # development tools, any command
#
# Creates .venv at the repository root, installs the pinned dependencies from constraints.txt
# (requirements.txt: what the demo needs; requirements-dev.txt in addition for pytest, ruff,
# colcon, or with --dev / IBVS_DEV=1) and both packages, and reinstalls only what changed since
# the last run. Each step prints a line, and pip a line per package it collects.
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
t0=$SECONDS

# Development tools for the test command and the linters, or when asked.
dev=${IBVS_DEV:-0}
if [ "${1:-}" = "--dev" ]; then
  dev=1
  shift
fi
case "${1:-} ${2:-} ${3:-}" in
  "python -m pytest"* | "pytest "* | "ruff "* | "python -m ruff"* | "colcon "*) dev=1 ;;
esac

pip=("$venv/bin/python" -m pip --disable-pip-version-check)
# pip, quiet: its full output goes to .venv/pip.log, a line per package collected and the
# result are shown; on a failure the end of the log. Keeps pip's exit status.
pipq() {
  local rc=0
  local cmd=$1
  shift
  "${pip[@]}" "$cmd" --progress-bar off "$@" > "$venv/pip.log" 2>&1 &
  local pid=$!
  tail -n +1 -f --pid="$pid" "$venv/pip.log" 2>/dev/null \
    | awk '/^(Collecting|Successfully installed|ERROR)/ {
        if ($1 == "Successfully") print "[env]   installed " NF - 2 " packages";
        else { sub(/ \(from .*/, ""); print "[env]   " $0 }
        fflush() }' >&2 || true
  wait "$pid" || rc=$?
  if [ "$rc" -ne 0 ]; then
    grep -v "^WARNING: Location" "$venv/pip.log" | tail -n 30 >&2
  fi
  return "$rc"
}

# A lock keeps concurrent invocations from installing at once.
exec 9>"$venv/.install-lock"
flock 9

# Dependencies: reinstall when constraints.txt or requirements change.
deps_stamp="$venv/.deps-stamp"
deps_hash=$(cat "$root/constraints.txt" "$root/requirements.txt" | sha256sum | cut -d' ' -f1)
if [ "$(cat "$deps_stamp" 2>/dev/null)" != "$deps_hash" ]; then
  echo "[env] installing the run-time dependencies (requirements.txt, pinned by constraints.txt)" >&2
  pipq install -c "$root/constraints.txt" -r "$root/requirements.txt"
  echo "$deps_hash" > "$deps_stamp"
fi
dev_stamp="$venv/.dev-stamp"
dev_hash=$(cat "$root/constraints.txt" "$root/requirements.txt" "$root/requirements-dev.txt" \
  | sha256sum | cut -d' ' -f1)
if [ "$dev" = 1 ] && [ "$(cat "$dev_stamp" 2>/dev/null)" != "$dev_hash" ]; then
  echo "[env] installing the development tools (requirements-dev.txt: pytest, ruff, colcon, casadi)" >&2
  pipq install -c "$root/constraints.txt" -r "$root/requirements-dev.txt"
  echo "$dev_hash" > "$dev_stamp"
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
  # compile the solver's numba passes into their cache now (10 to 20 s on 2 cores), not at
  # the first start of a controller node
  echo "[env] compiling the solver passes (core/ibvs_kernels.py)" >&2
  "$venv/bin/python" -c 'from ibvs_ilqg_ros.core import ibvs_kernels; ibvs_kernels.warm_up()'
  echo "$pkg_hash" > "$pkg_stamp"
  echo "[env] ready after $((SECONDS - t0)) s" >&2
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
