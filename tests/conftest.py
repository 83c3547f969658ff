"""Suite-wide set-up.

torch loads Triton (with its own LLVM) lazily, e.g. when the first optimizer is built;
if Drake's headless VTK renderer (Mesa llvmpipe, system LLVM) was used earlier in the
same process, that load segfaults. The whole suite runs in one process, so Triton is
loaded here, first (defgoal_sys.scene.builder does the same before it adds a renderer).
"""

import torch._dynamo  # noqa: F401  (imported for its side effect)
