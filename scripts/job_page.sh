#!/usr/bin/env bash
# The job page's figures (docs/benchmarks.md, "The job page's preview"): serves
# roimesh on a scratch data directory, submits the shared cortex with its RoI,
# waits for the job, then
#   SHOT=out.png   takes a headless Chromium screenshot of the job page
#                  (docs/job-page.png: BUDGET=20000), and
#   PREVIEW=1      times GET /preview whole and clipped, plain and gzipped
#                  (the first request reads the stored mesh; BUDGET=870000 for 1M cells).
# Usage: cargo build --release && BUDGET=20000 SHOT=/tmp/job.png scripts/job_page.sh
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-target/release/roimesh}
DATA=${DATA:-../shared/data}
PORT=${PORT:-8765}
BUDGET=${BUDGET:-20000}
BASE=http://127.0.0.1:$PORT
work=$(mktemp -d)
"$BIN" serve --data-dir "$work" --bind "127.0.0.1:$PORT" > "$work/serve.log" 2>&1 &
server=$!
trap 'kill $server 2>/dev/null; rm -rf "$work"' EXIT
for _ in $(seq 1 100); do curl -sf "$BASE/healthz" > /dev/null && break; sleep 0.1; done
field() { python3 -c "import json,sys; print(json.load(sys.stdin)$1)"; }
id=$(curl -sf -F surface=@"$DATA/cortex.off" -F roi=@"$DATA/cortex_roi.off" \
    -F node_budget="$BUDGET" "$BASE/v1/jobs" | field '["id"]')
status=queued
for _ in $(seq 1 1200); do
    status=$(curl -sf "$BASE/v1/jobs/$id" | field '["status"]')
    case $status in succeeded|failed|cancelled) break ;; esac
    sleep 0.5
done
echo "job $id: $status"
[ "$status" = succeeded ] || exit 1
view=$(curl -sf "$BASE/v1/jobs/$id" | field '["links"]["view"]')
if [ -n "${SHOT:-}" ]; then
    chromium --headless=new --no-sandbox --disable-gpu --use-angle=swiftshader \
        --enable-unsafe-swiftshader --window-size=1400,1700 --virtual-time-budget=15000 \
        --screenshot="$SHOT" "$BASE$view" 2> /dev/null
    echo "screenshot: $SHOT"
fi
if [ -n "${PREVIEW:-}" ]; then
    for query in "" "?clip=x:0.5" "?clip=y:0.4"; do
        curl -sf -o /dev/null -w "preview$query: %{size_download} bytes in %{time_total} s\n" \
            "$BASE/v1/jobs/$id/preview$query"
        curl -sf -H 'accept-encoding: gzip' -o /dev/null \
            -w "  gzipped: %{size_download} bytes in %{time_total} s\n" "$BASE/v1/jobs/$id/preview$query"
    done
    curl -sf "$BASE/v1/jobs/$id/report" | field '["elements"]' | sed 's/^/cells: /'
fi
