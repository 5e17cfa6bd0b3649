"""Speed benchmarks of snmpc (``python -m benchmarks``, ``benchmarks.levers``, ...).

They time the compiled fast solver: a compile a benchmark starts is waited for
(``SNMPC_JIT=wait``) rather than run in the background beside the timings; set
``SNMPC_JIT`` yourself to change that.
"""

import os

os.environ.setdefault("SNMPC_JIT", "wait")
