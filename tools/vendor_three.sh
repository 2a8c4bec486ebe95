#!/usr/bin/env bash
# Rebuilds src/dcmotion/assets/viewer/three.min.js: the parts of three.js the demo's 3D viewer
# uses (core, GLTFLoader, OrbitControls), tree-shaken into one minified ES module with esbuild,
# and three's MIT licence beside it. Needs node/npm and the npm registry; the result is committed,
# so the package itself needs neither.
#   tools/vendor_three.sh [THREE_VERSION]   (default 0.187.0, the version committed)
set -euo pipefail
version="${1:-0.187.0}"
repo="$(cd "$(dirname "$0")/.." && pwd)"
dest="$repo/src/dcmotion/assets/viewer"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cd "$work"
npm pack --silent "three@$version" >/dev/null
tar xzf "three-$version.tgz"
npm install --silent --no-save esbuild@0.28.2 >/dev/null
# the names viewer.js imports, and nothing else: esbuild drops the rest of three
cat > entry.js <<'JS'
export {
  AnimationMixer, Box3, BufferGeometry, Color, DirectionalLight, GridHelper,
  HemisphereLight, Line, LineBasicMaterial, LineDashedMaterial, Mesh, MeshBasicMaterial,
  PerspectiveCamera, PlaneGeometry, Scene, SkeletonHelper, Vector3, WebGLRenderer, REVISION,
} from "three";
export { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
export { OrbitControls } from "three/addons/controls/OrbitControls.js";
JS
mkdir -p node_modules && rm -rf node_modules/three && mv package node_modules/three
node_modules/.bin/esbuild entry.js --bundle --minify --format=esm --legal-comments=inline \
  --outfile="$dest/three.min.js" --log-level=warning
cp node_modules/three/LICENSE "$dest/THREE_LICENSE"
printf 'three.js %s (MIT, THREE_LICENSE), built by tools/vendor_three.sh\n' "$version" \
  > "$dest/THREE_VERSION"
ls -l "$dest"
