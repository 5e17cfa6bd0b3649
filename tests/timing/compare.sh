#!/usr/bin/env bash
# Wall and CPU time (both cores, child processes included) of some test files at a base
# commit and in the working tree, back to back, so that a shared machine's load is about
# the same for both.
#   tests/timing/compare.sh BASE_COMMIT tests/test_a.py "tests/test_b.py::test_c" ...
# The base's tests/ folder is exported to a temporary folder and run against the installed
# package; the options are the suite's (pyproject.toml).
set -euo pipefail
base=$1
shift
root=$(git rev-parse --show-toplevel)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
git -C "$root" archive "$base" tests | tar -x -C "$tmp"
opts=(-q -p no:cacheprovider -n 2 --dist loadgroup)
run() {  # label folder
    local label=$1 dir=$2 t0 t1 cpu
    t0=$(date +%s.%N)
    ( cd "$dir" && /usr/bin/time -o "$tmp/$label.time" -f "%U %S" \
        python -m pytest "${opts[@]}" "${files[@]}" > "$tmp/$label.log" 2>&1 ) || true
    t1=$(date +%s.%N)
    read -r user sys < <(tail -1 "$tmp/$label.time")  # after "Command exited with ..."
    printf '%s: %s; wall %.1f s, cpu %.1f s\n' "$label" "$(tail -1 "$tmp/$label.log")" \
        "$(echo "$t1 - $t0" | bc)" "$(echo "$user + $sys" | bc)"
    echo "$t1 - $t0" | bc > "$tmp/$label.wall"
    echo "$user + $sys" | bc > "$tmp/$label.cpu"
}
files=("$@")
run "base $base" "$tmp"
run "working tree" "$root"
printf 'ratio working tree / base: wall %.2f, cpu %.2f\n' \
    "$(echo "$(cat "$tmp/working tree.wall") / $(cat "$tmp/base $base.wall")" | bc -l)" \
    "$(echo "$(cat "$tmp/working tree.cpu") / $(cat "$tmp/base $base.cpu")" | bc -l)"
