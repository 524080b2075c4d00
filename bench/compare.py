"""Times PyTorch and onnxruntime on the same backbones and weights as posegnn, on this machine.

    python bench/compare.py [--shared ../shared] [--threads 2] [--json out.json]

ResNet50 uses the golden seeded weights (the arithmetic is what is timed; real ImageNet weights
cost the same). EfficientNet-Lite0 uses the real weights through a PyTorch definition written
here (TF "same" padding, ReLU6, eps 1e-3), checked against the golden reference before timing.
Both are exported to ONNX for onnxruntime. Each figure is the median of repeated forward passes
after warm-up, in milliseconds per batch and per image.
"""
import argparse, json, os, platform, statistics, tempfile, time

import numpy as np
import onnxruntime as ort
import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision
from safetensors.torch import load_file


class SameConv(nn.Conv2d):
    """Conv2d with TensorFlow 'SAME' padding (odd zero at the bottom / right)."""

    def forward(self, x):
        h, w = x.shape[-2:]
        k, s = self.kernel_size[0], self.stride[0]
        ph = max((-(-h // s) - 1) * s + k - h, 0)
        pw = max((-(-w // s) - 1) * s + k - w, 0)
        x = F.pad(x, [pw // 2, pw - pw // 2, ph // 2, ph - ph // 2])
        return F.conv2d(x, self.weight, None, self.stride, 0, 1, self.groups)


class MBConv(nn.Module):
    def __init__(self, cin, cout, k, s, t):
        super().__init__()
        mid = cin * t
        if t != 1:
            self._expand_conv = SameConv(cin, mid, 1, bias=False)
            self._bn0 = nn.BatchNorm2d(mid, eps=1e-3)
        self.t = t
        self._depthwise_conv = SameConv(mid, mid, k, s, groups=mid, bias=False)
        self._bn1 = nn.BatchNorm2d(mid, eps=1e-3)
        self._project_conv = SameConv(mid, cout, 1, bias=False)
        self._bn2 = nn.BatchNorm2d(cout, eps=1e-3)
        self.res = s == 1 and cin == cout

    def forward(self, x):
        y = F.relu6(self._bn0(self._expand_conv(x))) if self.t != 1 else x
        y = F.relu6(self._bn1(self._depthwise_conv(y)))
        y = self._bn2(self._project_conv(y))
        return y + x if self.res else y


class EfficientNetLite0(nn.Module):
    STAGES = [(1, 3, 1, 1, 32, 16), (2, 3, 2, 6, 16, 24), (2, 5, 2, 6, 24, 40),
              (3, 3, 2, 6, 40, 80), (3, 5, 1, 6, 80, 112), (4, 5, 2, 6, 112, 192),
              (1, 3, 1, 6, 192, 320)]

    def __init__(self):
        super().__init__()
        self._conv_stem = SameConv(3, 32, 3, 2, bias=False)
        self._bn0 = nn.BatchNorm2d(32, eps=1e-3)
        blocks = []
        for n, k, s, t, cin, cout in self.STAGES:
            for i in range(n):
                blocks.append(MBConv(cin if i == 0 else cout, cout, k, s if i == 0 else 1, t))
        self._blocks = nn.ModuleList(blocks)
        self._conv_head = SameConv(320, 1280, 1, bias=False)
        self._bn1 = nn.BatchNorm2d(1280, eps=1e-3)
        self._fc = nn.Linear(1280, 1000)

    def forward(self, x):
        x = F.relu6(self._bn0(self._conv_stem(x)))
        for b in self._blocks:
            x = b(x)
        return F.relu6(self._bn1(self._conv_head(x))).mean((2, 3))


class ResNetTrunk(nn.Module):
    def __init__(self, m):
        super().__init__()
        self.m = m

    def forward(self, x):
        m = self.m
        x = m.maxpool(m.relu(m.bn1(m.conv1(x))))
        return m.layer4(m.layer3(m.layer2(m.layer1(x)))).mean((2, 3))


def median_ms(fn, warmup, reps):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def models(shared):
    r = torchvision.models.resnet50()
    r.load_state_dict({k: v.float() for k, v in
                       load_file(os.path.join(shared, "golden/resnet50_random_f16.safetensors")).items()})
    e = EfficientNetLite0()
    sd = load_file(os.path.join(shared, "weights/efficientnet_lite0.safetensors"))
    e.load_state_dict(sd)
    e.eval()
    ref = load_file(os.path.join(shared, "golden/efficientnet_lite0_reference.safetensors"))
    # The golden input's memory is NHWC under an NCHW shape (see tests/backbone_golden.rs).
    x = ref["input"].reshape(4, 224, 224, 3).permute(0, 3, 1, 2).contiguous()
    with torch.no_grad():
        err = ((e(x) - ref["pooled"]).abs().max() / ref["pooled"].abs().max()).item()
    assert err < 1e-4, f"PyTorch EfficientNet-Lite0 disagrees with the reference: {err}"
    return {"resnet50": ResNetTrunk(r).eval(), "efficientnet_lite0": e}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", default=os.environ.get("POSEGNN_SHARED_DIR", "../shared"))
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, model in models(args.shared).items():
            onnx_path = os.path.join(tmp, f"{name}.onnx")
            torch.onnx.export(model, torch.randn(1, 3, 224, 224), onnx_path, dynamo=False,
                              input_names=["x"], output_names=["y"],
                              dynamic_axes={"x": {0: "n"}, "y": {0: "n"}}, opset_version=17)
            so = ort.SessionOptions()
            so.intra_op_num_threads = args.threads
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            sess = ort.InferenceSession(onnx_path, so, providers=["CPUExecutionProvider"])
            for batch in (1, 8):
                x = torch.randn(batch, 3, 224, 224)
                xn = x.numpy()
                reps = 20 if batch == 1 else 6
                if name == "efficientnet_lite0":
                    reps *= 4
                with torch.inference_mode():
                    pt = median_ms(lambda: model(x), 3, reps)
                ox = median_ms(lambda: sess.run(None, {"x": xn}), 3, reps)
                for impl, ms in (("pytorch", pt), ("onnxruntime", ox)):
                    rows.append({"model": name, "batch": batch, "impl": impl,
                                 "ms_per_batch": round(ms, 2), "ms_per_image": round(ms / batch, 2)})
                    print(f"{name}/batch{batch} {impl:12s} {ms:8.2f} ms/batch {ms / batch:8.2f} ms/image")
    info = {"cpu": platform.processor() or platform.machine(), "threads": args.threads,
            "torch": torch.__version__, "onnxruntime": ort.__version__, "rows": rows}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(info, f, indent=1)


if __name__ == "__main__":
    main()
