"""Photofield's engine: ingest → sfm → train → export → evaluate, and the job runtime.

`import zlib` first: pycolmap ships its own zlib, and if it loads before the system libz, later PNG writes
(cv2, Pillow) crash the process. Importing zlib here binds the system library first for every entry point.
"""

import zlib  # noqa: F401  (load order matters; see above)
