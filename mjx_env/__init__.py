"""mjx_env: a simulated robot fleet (MuJoCo MJX) that yields hhmm_jax traces."""
