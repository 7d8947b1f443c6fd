import jax

from hetero_h._jaxcompat import start_cpu_backend_single_threaded

jax.config.update("jax_enable_x64", True)
# jax 0.10.2 CPU: batched LAPACK kernels can deadlock on a multi-thread pool (see _jaxcompat)
start_cpu_backend_single_threaded()
