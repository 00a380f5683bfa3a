"""Each of losses.py, gasmono.py and poses.py's geometry copies into an empty folder and works there alone: no
other module of ours, no pycolmap, no POSIX-only fcntl (a user's project on another platform)."""
import os
import shutil
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ALONE = '''
import sys
sys.modules["fcntl"] = None  # absent, as on Windows: importing it raises ImportError
sys.modules["pycolmap"] = None
import torch
import {module}
{check}
print("ok")
'''
CHECKS = {  # what each module must still do on its own, against a reference
    "poses": "img = torch.rand(2, 3, 8, 12)\n"
             "K = torch.tensor([[10., 0, 6, 0], [0, 10., 4, 0], [0, 0, 1, 0], [0, 0, 0, 1]]).expand(2, 4, 4)\n"
             "out = poses.warp(img, torch.full((2, 1, 8, 12), 2.0), torch.eye(4).expand(2, 4, 4), K, "
             "torch.linalg.inv(K))\n"
             "assert torch.allclose(out, img, atol=1e-5)  # the identity pose warps an image onto itself",
    "losses": "x = torch.rand(1, 3, 8, 8)\n"
              "assert float(losses.photometric_error(x, x).abs().max()) < 1e-6  # an image against itself",
    "gasmono": "net = gasmono.build_depth_net('resnet18')\n"
               "disps = net(torch.rand(1, 3, 64, 64))\n"
               "assert len(disps) == 4 and all(0 <= float(d.min()) <= float(d.max()) <= 1 for d in disps)",
}


def test_each_module_copies_out_alone(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    for module, check in CHECKS.items():
        folder = tmp_path / module
        folder.mkdir()
        shutil.copy(os.path.join(ROOT, f"{module}.py"), folder)
        run = subprocess.run([sys.executable, "-c", ALONE.format(module=module, check=check)], cwd=folder,
                             env=env, capture_output=True, text=True, timeout=120)
        assert run.returncode == 0 and run.stdout.strip().endswith("ok"), f"{module}.py alone: {run.stderr[-2000:]}"
