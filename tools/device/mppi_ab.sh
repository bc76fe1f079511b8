#!/usr/bin/env bash
# MPPI frequency, a change against its baseline in the same device call (after staging the 3 parts):
#   source tools/device/env.sh && bash tools/device/mppi_ab.sh "$OUT" OVERLAY_DIR
# OVERLAY_DIR holds the baseline's versions of the changed files at their repo paths (e.g.
# `git show HEAD:idf/control/mppi.py > ab-base/idf/control/mppi.py`); the baseline runs from a copy
# of the tree with them laid over it. Per setting (SETTINGS: none = unpinned, warm3 = 3 CPUs per
# stack kept warm) the arms run interleaved: base, new, then new with each VARIANTS flag set
# ("name=flag,flag,..."). TRIALS trials per arm (original and modified), one stack; DEVICE (cuda)
# and EXTRA (more experiment flags, e.g. "--particles 100") for a smoke run on the CPU.
set -u
out=${1:?output folder}
overlay=${2:?baseline overlay folder}
card=$(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -1)
echo "card: $card  cpus: $(nproc)  $(date -u +%FT%TZ)"
base=/tmp/idf-ab-base
rm -rf "$base" && mkdir -p "$base"
tar -C "$PWD" --exclude=./.device --exclude=./.device-lite --exclude=./clients/rust/target --exclude=./.venv --exclude=./data --exclude=./.git -cf - . | tar -C "$base" -xf -
cp -r "$overlay"/. "$base"/
here=$PWD
run_arm() {  # name tree flags...
  local name=$1 tree=$2; shift 2
  (cd "$tree" && PYTHONPATH="$tree:${PYTHONPATH:-}" python3 -m services.controller.experiments mppi \
     --trials "${TRIALS:-3}" --jobs 1 --device "${DEVICE:-cuda}" ${EXTRA:-} "$@" --out "$out/exp-mppi-freq-$name.json" 2>&1 \
     | tail -1 | cut -c1-400)
}
for setting in ${SETTINGS:-none warm3}; do
  case $setting in
    warm3) flags=(--cpus-per-stack 3 --keep-warm) ;;
    *) flags=() ;;
  esac
  run_arm "$setting-base" "$base" "${flags[@]}"
  run_arm "$setting-new" "$here" "${flags[@]}"
  for v in ${VARIANTS:-}; do
    vname=${v%%=*}; vflags=${v#*=}
    cflags=()
    for f in ${vflags//,/ }; do cflags+=("--controller-flag=$f"); done
    run_arm "$setting-$vname" "$here" "${flags[@]}" "${cflags[@]}"
  done
done
python3 - "$out" <<'EOF'
import json, pathlib, sys
for f in sorted(pathlib.Path(sys.argv[1]).glob("exp-mppi-freq-*.json")):
    d = json.loads(f.read_text())
    row = [f.stem[len("exp-mppi-freq-"):]]
    for arm in ("original", "modified"):
        a = d.get(arm) or {}
        t = a.get("timing_ms", {})
        row.append(f"{arm} {a.get('freq_hz', float('nan')):.1f} Hz total {t.get('mppi.total', float('nan')):.2f} ms "
                   f"fk {t.get('mppi.fk', float('nan')):.2f} coll {t.get('mppi.collision', float('nan')):.2f} "
                   f"cost {t.get('mppi.cost', float('nan')):.2f} q {t.get('idf_query', float('nan')):.2f}")
    print(" | ".join(row))
EOF
