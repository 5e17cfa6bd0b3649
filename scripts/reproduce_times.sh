#!/bin/bash
# Wall time of `snmpc reproduce` with another version's source and with this one,
# alternating (old, new, old, new), and whether the two give the same study.
#   scripts/reproduce_times.sh OLD_SRC [ROUNDS]
# OLD_SRC: the src folder of the other version (e.g. a `git worktree` of it).
set -euo pipefail
old_src=$(realpath "$1"); rounds=${2:-2}
new_src=$(realpath "$(dirname "$0")/../src")
out=$(mktemp -d)
for ((r = 0; r < rounds; r++)); do
  for v in old new; do
    src=$old_src; [ "$v" = new ] && src=$new_src
    rm -rf "$out/$v"
    start=$(date +%s.%N)
    PYTHONPATH=$src python -m snmpc reproduce --out "$out/$v" --no-progress > "$out/$v.log" 2>&1
    end=$(date +%s.%N)
    echo "reproduce $v: $(echo "$end - $start" | bc) s (load $(cut -d' ' -f1 /proc/loadavg))"
  done
done
python "$(dirname "$0")/compare_studies.py" "old=$out/old" "new=$out/new" | grep "to the bit"
