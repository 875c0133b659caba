"""Code the tests and benchmarks share: glTF writing, an independent glTF reader, mesh
generators, error metrics, the tangent oracle's files and the mutation fuzzer.

Why a package here: each helper is written once and imported from one place, so no test module
imports another (a test file holds tests and the helpers only it needs). Benchmarks import it as
`tests.support` too: importing it loads neither a test module nor `conftest.py`, and nothing in
it imports pytest, so `python -m benchmarks.run` measures with the very generators and metrics the
tests assert with. It stays under `tests/` because it is test code: it writes invalid glTF on
purpose, and the installed packages (`cooker`, `runtime`) must never depend on it.

Modules:

* `paths`: where the repository and the read-only shared data (corpus, oracle) live.
* `gltf`: a glTF builder from numpy arrays that writes `.gltf` + `.bin` or `.glb`, the GLB
  container packer and splitter, and the hand-laid quad asset of the security and validate tests.
* `gltf_reference`: the independent glTF reader the cooker is measured against (imports nothing
  from `cooker`).
* `meshes`: parametric meshes (quad, plane grid, height field, torus, UV sphere, cylinder band).
* `metrics`: error measures (angle between vectors, tangents against a reference).
* `tangent_oracle`: the files of the reference MikkTSpace output and how to line them up with
  the corpus.
* `mikktspace_c`: the reference MikkTSpace in C from the shared folder, built with the system
  compiler and run on unwelded corners (tests compare with it, the benchmark times it).
* `fuzz`: the mutation fuzzer run by `make fuzz` (`python -m tests.support.fuzz`).
* `scenes`: editable tables of a cooked file, seed scenes, and the verdicts of `runtime.open`,
  `validate` and `inspect` on one file, with the rule by which they must agree.
* `scene_fuzz`: the structure-aware `.hscene` fuzzer run by `make fuzz` (fields rewritten,
  CRCs recomputed; `python -m tests.support.scene_fuzz`).
* `builds`: source trees for the build tests and benchmark, a job runner that kills its worker
  process, and comparisons of output trees and reports.
* `files`: hostile file-system entries (FIFO, device links, loops, sockets), the atomic writer's
  leftover temporaries, and a CLI runner with a timeout so that a blocking open fails fast.
* `pictures`: an independent PNG decoder and the scenes the render tests picture (planes, spheres
  facing in or out: a sky dome, a room, an object inside them).
"""
