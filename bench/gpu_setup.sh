# Source at the start of a device-machine command (the GPU image lacks mujoco, mujoco-mjx, brax):
#   source bench/gpu_setup.sh
# Installs the wheels that ../shared/tools/fetch-gpu-wheels put in .whl/ (carried) and this
# project into .site/, offline.
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target .site .whl/*.whl || return 1
export PYTHONPATH=$PWD/.site
python3 -m pip install -q --no-index --no-deps --no-build-isolation --target .site . || return 1
export ICARUS_JAX_CACHE=${ICARUS_JAX_CACHE:-/tmp/icarus_xla}
python3 -c "import jax, mujoco; print('jax', jax.__version__, jax.devices(), 'mujoco', mujoco.__version__)"
