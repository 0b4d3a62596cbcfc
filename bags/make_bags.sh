#!/usr/bin/env bash
# Regenerate the fixture bags bit for bit: bags/make_bags.sh [OUTDIR [NAME...]]   (default: bags/, all)
# Each bag comes from `simulate` with a fixed seed and config (config/simulate_<name>.yaml).
# SIMULATE may name the executable; by default the installed one, else the module.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
out="${1:-$root/bags}"
shift $(( $# > 0 ? 1 : 0 ))
if [[ $# -gt 0 ]]; then names=("$@"); else names=(static4 dynamic4); fi
if [[ -n "${SIMULATE:-}" ]]; then
    sim=("$SIMULATE")
elif [[ -x "$root/install/virtual_gyro/lib/virtual_gyro/simulate" ]]; then
    sim=("$root/install/virtual_gyro/lib/virtual_gyro/simulate")
else
    sim=(python3 -m virtual_gyro.tools.simulate)
fi
mkdir -p "$out"
for name in "${names[@]}"; do
    "${sim[@]}" "$out/$name" --config "$root/config/simulate_$name.yaml" --quiet
    echo "wrote $out/$name ($(du -sh "$out/$name" | cut -f1))"
done
