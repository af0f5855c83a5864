"""Train PySKL's ST-GCN on a harsim export, a few steps on CPU (README, issue 10; not in make test).

    harsim export out/daily-living --to pyskl --out out/daily-living.pkl
    python -m venv /tmp/pysklenv && /tmp/pysklenv/bin/pip install torch==2.13.0 "setuptools<70" wheel
    /tmp/pysklenv/bin/pip install --no-build-isolation mmcv==1.7.2
    /tmp/pysklenv/bin/pip install scipy requests decord tqdm fvcore matplotlib pymemcache
    git clone https://github.com/kennymckormick/pyskl && cd pyskl   # then the 'openni15' Graph patch (README)
    /tmp/pysklenv/bin/pip install --no-deps -e .
    /tmp/pysklenv/bin/python docs/examples/train_gcn_pyskl.py out/daily-living.pkl

PySKL's Graph knows only its built-in layouts: the README gives the patch that adds 'openni15'.
"""
import pickle, sys, time, types
import torch

# mmcv 1.x imports torchvision at start-up (model zoo, transforms); PyPI's torchvision does not load
# beside this machine's torch build, and none of it is used here.
_tv = types.ModuleType("torchvision"); _tv.__version__ = "0.0.0"
for _m in ("models", "ops", "transforms"):
    setattr(_tv, _m, types.ModuleType(f"torchvision.{_m}")); sys.modules.setdefault(f"torchvision.{_m}", getattr(_tv, _m))
sys.modules.setdefault("torchvision", _tv)
from pyskl.datasets.pipelines import Compose
from pyskl.models import build_model
from mmcv.parallel import collate

import numpy as np
torch.manual_seed(0)
np.random.seed(0)      # the frame sampling draws from numpy
data = pickle.load(open(sys.argv[1], "rb"))
pipeline = Compose([
    dict(type="PreNormalize3D", zaxis=[2, 1], xaxis=[5, 3]),
    dict(type="GenSkeFeat", dataset="nturgb+d", feats=["j"]),
    dict(type="UniformSample", clip_len=64),
    dict(type="PoseDecode"),
    dict(type="FormatGCNInput", num_person=1),
    dict(type="Collect", keys=["keypoint", "label"], meta_keys=[]),
    dict(type="ToTensor", keys=["keypoint"]),
])
train = set(data["split"]["xsub_train"])
ann = [a for a in data["annotations"] if a["frame_dir"] in train]
n_classes = len(data["label_names"])
samples = [pipeline(dict(a, start_index=0, modality="Pose", test_mode=False)) for a in ann[:16]]
print("pipeline output keypoint", tuple(samples[0]["keypoint"].shape), "label", samples[0]["label"])
model = build_model(dict(type="RecognizerGCN",
                         backbone=dict(type="STGCN", graph_cfg=dict(layout="openni15", mode="stgcn_spatial"),
                                       base_channels=16),
                         cls_head=dict(type="GCNHead", num_classes=n_classes, in_channels=64)))
batch = collate(samples, samples_per_gpu=len(samples))
keypoint, label = batch["keypoint"], torch.as_tensor(batch["label"])
opt = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9)
model.train()
for step in range(3):
    t0 = time.time()
    losses = model(keypoint, label, return_loss=True)
    total = sum(v for k, v in losses.items() if "loss" in k)
    opt.zero_grad(); total.backward(); opt.step()
    print(f"step {step}: loss {float(total.detach()):.4f} ({time.time() - t0:.2f} s on CPU)")
print("parameters", sum(p.numel() for p in model.parameters()))
