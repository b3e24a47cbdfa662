#!/usr/bin/env bash
# Regenerates every figure and number the README shows (about 5 minutes on 2 cores).
#   bash docs/make_figures.sh
set -euo pipefail
cd "$(dirname "$0")/.."
R=runs/readme
mkdir -p "$R" docs/figures
swarm up configs/paper.toml --out "$R/paper" --no-live
swarm up configs/paper.toml --out "$R/paper-nominal" --no-live --set controller.barrier=none
swarm plot "$R/paper" --overlay "$R/paper-nominal" --animate
for f in distances trajectories errors; do
  cp "$R/paper/$f-vs-paper-nominal.png" "docs/figures/paper-$f.png"
done
cp "$R/paper/animation.gif" docs/figures/paper-animation.gif
if command -v chromium >/dev/null && python -c "import rerun" 2>/dev/null; then
  python docs/make_viewer_screenshot.py "$R/paper" docs/figures/viewer.png  # ~5 min more
fi
for s in paper-latency-dropout controllers monte-carlo estimators; do
  swarm sweep "configs/sweeps/$s.toml" --out "$R/sweeps/$s"
done
cp "$R/sweeps/paper-latency-dropout/heatmap-min_d.png" docs/figures/paper-latency-dropout-min-d.png
cp "$R/sweeps/controllers/heatmap-collided.png" docs/figures/controllers-collided.png
cp "$R/sweeps/controllers/min-d.png" docs/figures/controllers-min-d.png
cp "$R/sweeps/estimators/min-d-points.png" docs/figures/estimators-min-d-points.png
for s in paper-latency-dropout controllers monte-carlo estimators; do
  echo "== $s"; sed -n '/## Comparison/,/^$/p;/^| /p' "$R/sweeps/$s/report.md" | sort -u
done
# The latency margin (docs/prediction.md; 44 + 22 min on a loaded 2-core machine) and why the
# model-based prediction stops helping
swarm margin configs/sweeps/latency-margin.toml --out "$R/margin" --only none --only divergent_flow \
  --only "divergent_flow + constant_velocity" --only "divergent_flow + model"
swarm margin configs/sweeps/latency-margin.toml --out "$R/margin" --only cbf_qp \
  --only "cbf_qp + model" --axis sense
cp "$R/margin/margin.png" docs/figures/latency-margin.png
python benchmarks/prediction_error.py --latency 0.1 0.2 --out docs/figures/prediction-error.png
