#!/usr/bin/env bash
# Copy an experiment's report (report.md, report.json and its PNGs; no run folders) into
# docs/reproduction/<chapter>/, e.g. after
#   qdjax experiment thesis:serene --out runs/serene --seeds 5 --budget-scale 0.01
#   bash docs/reproduction/collect.sh runs/serene serene
set -euo pipefail
src=${1:?experiment folder}; chapter=${2:?chapter name}
dst=$(dirname "$0")/$chapter
mkdir -p "$dst"
rm -f "$dst"/*.png "$dst"/report.md "$dst"/report.json
cp "$src"/report.md "$src"/report.json "$dst"/
for f in $(python3 -c "import json,sys; print(' '.join(f for f in json.load(open(sys.argv[1]))['files'] if f.endswith('.png')))" "$src/report.json"); do
  cp "$src/$f" "$dst/"
done
echo "copied $(ls "$dst" | wc -l) files into $dst"
