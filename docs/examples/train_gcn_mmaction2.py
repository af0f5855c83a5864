"""Train MMAction2's ST-GCN on a harsim export, a few steps on CPU (README, issue 10; not in make test).

    harsim export out/daily-living --to pyskl --out out/daily-living.pkl
    python -m venv /tmp/mmenv && /tmp/mmenv/bin/pip install torch==2.13.0 mmengine==0.10.7 \
        mmcv-lite==2.1.0 scipy importlib_metadata opencv-python-headless einops
    /tmp/mmenv/bin/pip install --no-deps mmaction2==1.2.0   # + mmaction/models/localizers/drn from its repo
    /tmp/mmenv/bin/python docs/examples/train_gcn_mmaction2.py out/daily-living.pkl

The export's ``graph`` (harsim.datasets.export.OPENNI15_GRAPH) is the layout; the 3D pipeline is MMAction2's.
"""
import pickle, sys, time
import numpy as np
import types
import torch

# mmaction2 1.2.0 imports every model at registration, DRN's loss among them, which needs torchvision;
# PyPI's torchvision does not load beside this machine's torch build, and DRN is not used here.
_tv = types.ModuleType("torchvision"); _tv.ops = types.ModuleType("torchvision.ops")
sys.modules.setdefault("torchvision", _tv); sys.modules.setdefault("torchvision.ops", _tv.ops)
from mmaction.utils import register_all_modules
from mmaction.registry import MODELS, TRANSFORMS
from mmengine.dataset import Compose, pseudo_collate

register_all_modules()
import numpy as np
torch.manual_seed(0)
np.random.seed(0)      # the frame sampling draws from numpy
data = pickle.load(open(sys.argv[1], "rb"))
graph = data["graph"]
graph = dict(num_node=graph["num_node"], inward=[tuple(e) for e in graph["inward"]], center=graph["center"])
pipeline = Compose([
    dict(type="PreNormalize3D", zaxis=[2, 1], xaxis=[5, 3], align_center=True),   # z: TORSO->NECK, x: R_SHOULDER->L_SHOULDER; centre: the last joint (R_FOOT)
    dict(type="GenSkeFeat", dataset="nturgb+d", feats=["j"]),
    dict(type="UniformSampleFrames", clip_len=64),
    dict(type="PoseDecode"),
    dict(type="FormatGCNInput", num_person=1),
    dict(type="PackActionInputs"),
])
train_ids = set(data["split"]["xsub_train"])
ann = [a for a in data["annotations"] if a["frame_dir"] in train_ids]
n_classes = len(data["label_names"])
print("annotations", len(data["annotations"]), "train", len(ann), "classes", n_classes, "keypoint", ann[0]["keypoint"].shape, ann[0]["keypoint"].dtype)
samples = [pipeline(dict(a, start_index=0, modality="Pose")) for a in ann[:16]]
print("pipeline output inputs", tuple(samples[0]["inputs"].shape), "label", samples[0]["data_samples"].gt_label)
model = MODELS.build(dict(type="RecognizerGCN",
                          backbone=dict(type="STGCN", graph_cfg=dict(layout=graph, mode="stgcn_spatial"),
                                        in_channels=3, base_channels=16, num_stages=4, inflate_stages=[3], down_stages=[3]),
                          cls_head=dict(type="GCNHead", num_classes=n_classes, in_channels=32)))
opt = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9)
batch = model.data_preprocessor(pseudo_collate(samples), training=True)
losses = []
for step in range(3):
    t0 = time.time()
    loss = model(**batch, mode="loss")
    total = sum(v for k, v in loss.items() if "loss" in k)
    opt.zero_grad(); total.backward(); opt.step()
    losses.append(float(total.detach()))
    print(f"step {step}: loss {float(total.detach()):.4f} ({time.time() - t0:.2f} s on CPU)")
print("parameters", sum(p.numel() for p in model.parameters()))
