"""Why ``import hecrl_agents`` loads triton first, and that it does not pay for torch._dynamo.

Triton (in CUDA torch wheels; torch's optimisers import it lazily, through torch._dynamo) crashes the
process when its LLVM is loaded after Mesa's EGL driver, i.e. after any rendered MuJoCo frame.
``hecrl_agents`` loads triton up front (about 0.5 s); it used to import all of torch._dynamo for that,
which took longer than torch itself and every hecrl-* command and worker process paid it.
"""

import importlib.util
import subprocess
import sys

AFTER_A_FRAME = """
import os
os.environ.setdefault("MUJOCO_GL", "egl")
import hecrl_agents, torch
import gymnasium as gym
env = gym.make("hecrl_envs:HECRL/PPP-Cube-1-v0", render_mode="rgb_array")
env.reset(seed=0)
assert env.render().shape == (128, 128, 3)
import torch._dynamo  # what the first optimiser step imports
p = torch.nn.Parameter(torch.zeros(3))
optimiser = torch.optim.Adam([p])
p.sum().backward()
optimiser.step()
print("stepped")
"""


def run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)


def test_importing_the_agents_loads_triton_and_not_dynamo():
    done = run("import sys, hecrl_agents; print('torch._dynamo' in sys.modules, 'triton' in sys.modules)")
    assert done.returncode == 0, done.stderr[-2000:]
    has_triton = importlib.util.find_spec("triton") is not None
    assert done.stdout.split() == ["False", str(has_triton)]


def test_an_optimiser_step_after_a_rendered_frame_does_not_crash():
    done = run(AFTER_A_FRAME)
    assert done.returncode == 0 and "stepped" in done.stdout, (done.returncode, done.stderr[-2000:])
