#!/usr/bin/env bash
# One feature set for every dependency, whichever packages are built: after the workspace is
# built, `cargo build --release -p <any member>` (or its tests) compiles no dependency again.
# Checked without building: each member's resolved features (cargo tree, with and without
# dev-dependencies) must be exactly the workspace's. The workspace-hack crate deps/ (managed by
# cargo-hakari) is what makes it so; after adding or changing a dependency run
#   cargo install cargo-hakari && cargo hakari generate && cargo hakari manage-deps
set -euo pipefail
cd "$(dirname "$0")/.."

resolved() { # edges, cargo tree selection...
  local edges=$1; shift
  cargo tree --locked "$@" -e "$edges" -f '{p}|{f}' --prefix none \
    | sed 's/ (\*)//; s/ (proc-macro)//' | grep -v '^hint-' | sort -u
}
members=$(cargo tree --locked --workspace --depth 0 -e normal -f '{p}' --prefix none \
  | awk '/^hint-/ {print $1}' | sort -u)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
status=0
for edges in normal,build,dev normal,build; do
  resolved "$edges" --workspace > "$tmp/workspace"
  for m in $members; do
    resolved "$edges" -p "$m" > "$tmp/member"
    differ=$(comm -23 "$tmp/member" "$tmp/workspace")
    if [ -n "$differ" ]; then
      echo "$m ($edges): these dependencies resolve other features than in the workspace build:"
      echo "$differ" | sed 's/^/    /'
      status=1
    fi
  done
done
if [ $status = 0 ]; then
  echo "one feature set: $(echo "$members" | wc -w) members resolve every dependency as the workspace does"
else
  echo "run: cargo hakari generate && cargo hakari manage-deps" >&2
fi
exit $status
