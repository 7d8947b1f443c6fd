import jax

from hetero_h._jaxcompat import start_cpu_backend_single_threaded
from hetero_h.compile_cache import enable_compilation_cache

jax.config.update("jax_enable_x64", True)
# jax 0.10.2 CPU: batched LAPACK kernels can deadlock on a multi-thread pool (see _jaxcompat)
start_cpu_backend_single_threaded()
# the persistent compilation cache outside the clone (HETERO_H_CACHE moves it or turns it off):
# the suite's xdist workers and later runs read back what another compiled
enable_compilation_cache()
