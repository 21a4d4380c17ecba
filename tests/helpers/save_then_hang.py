"""Saves step 1 of a large state, then starts saving step 2 and waits to be killed.

python save_then_hang.py CHECKPOINT_DIR
"""

import sys
import time

import jax.numpy as jnp

from fmdepth_jax.train import checkpointing

directory = sys.argv[1]
ckpt = checkpointing.Checkpointer(directory, keep=3, keep_best=0, async_save=True)
state = {"step": jnp.asarray(1), "params": {"w": jnp.full((128, 1024, 1024), 1.0, jnp.float32)}}
ckpt.save(1, state, {"position": 1})
ckpt.wait()
print("saved 1", flush=True)
big = {"step": jnp.asarray(2), "params": {"w": jnp.full((128, 1024, 1024), 2.0, jnp.float32)}}
ckpt.save(2, big, {"position": 2})
print("saving 2", flush=True)
time.sleep(600)
