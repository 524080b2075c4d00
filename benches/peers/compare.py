"""Times posegnn, PyTorch and onnxruntime on the same backbones and weights, alternating, and
prints the ratios.

    cargo build --release --example backbone_time --example fma_peak
    python benches/peers/compare.py [--shared ../shared] [--threads 2] [--rounds 3] [--json out.json]
                            [--only-onnxruntime [--bf16]] [--isas avx512,avx2]

Each round times, for every model and batch size, PyTorch, onnxruntime, posegnn (its own
kernels), posegnn with candle's matmul for the dense convolutions (`POSEGNN_KERNELS=stock`,
the path before backbone/sgemm.rs) and posegnn's opt-in bf16 path (`POSEGNN_KERNELS=bf16`: AMX
or AVX512-BF16; f32 where the CPU has neither), one after the other,
so slow and fast phases of a noisy machine fall on every implementation alike; the table shows
the median over rounds. posegnn runs once per kernel backend in `--isas` (default: every one
this CPU has, from `examples/fma_peak`; `POSEGNN_ISA` forces each), the first being the one a
plain run picks. The floor is the model's FLOPs (counted by PyTorch) at this machine's fp32 peak
on the first backend (`examples/fma_peak`); every backend's peak is in the JSON.
`--only-onnxruntime` times posegnn and onnxruntime alone, in turn: rounds a fifth as long, so a
noisy machine's phases split them less (`--bf16` adds the bf16 kernels to them).

ResNet50 uses the golden seeded weights (the arithmetic is what is timed; real ImageNet weights
cost the same). EfficientNet-Lite0 uses the real weights through a PyTorch definition written
here (TF "same" padding, ReLU6, eps 1e-3), checked against the golden reference before timing.
Both are exported to ONNX for onnxruntime. Each figure is the median of repeated forward passes
after warm-up, in milliseconds per batch and per image.
"""
import argparse, math, json, os, platform, re, statistics, subprocess, tempfile, time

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


OURS_NAME = {"resnet50": "resnet50", "efficientnet_lite0": "efficientnet-lite0"}
WEIGHTS = {"resnet50": "golden/resnet50_random_f16.safetensors",
           "efficientnet_lite0": "weights/efficientnet_lite0.safetensors"}


def ours_ms(binary, shared, name, batch, reps, threads, kernels, isa=None):
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads), POSEGNN_KERNELS=kernels)
    if isa:
        env["POSEGNN_ISA"] = isa
    out = subprocess.run([binary, OURS_NAME[name], os.path.join(shared, WEIGHTS[name]),
                          str(batch), str(reps)], env=env, check=True, capture_output=True,
                         text=True).stdout
    return json.loads(out.strip().splitlines()[-1])["ms_per_batch"]


def peak_gflops(binary):
    """{isa: the best GFLOP/s over its thread counts}, best backend first."""
    if not os.path.exists(binary):
        return {}
    out = subprocess.run([binary], check=True, capture_output=True, text=True).stdout
    peaks = {}
    for isa, _, g in re.findall(r"(\w+), ([0-9]+) thread\(s\): ([0-9.]+) GFLOP/s", out):
        peaks[isa] = max(peaks.get(isa, 0.0), float(g))
    return peaks


def flops(model):
    from torch.utils.flop_counter import FlopCounterMode
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(torch.randn(1, 3, 224, 224))
    return counter.get_total_flops()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", default=os.environ.get("POSEGNN_SHARED_DIR", "../shared"))
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--ours", default="target/release/examples/backbone_time",
                    help="posegnn's timing binary (cargo build --release --example backbone_time)")
    ap.add_argument("--peak", default="target/release/examples/fma_peak")
    ap.add_argument("--json")
    ap.add_argument("--isas", help="comma-separated kernel backends to time posegnn on "
                    "(default: every one fma_peak finds, best first)")
    ap.add_argument("--only-onnxruntime", action="store_true",
                    help="time ours and onnxruntime only (shorter rounds, fewer processes "
                         "between the two: the quieter side-by-side)")
    ap.add_argument("--bf16", action="store_true",
                    help="with --only-onnxruntime, time the opt-in bf16 kernels too")
    args = ap.parse_args()
    if not os.path.exists(args.ours):
        raise SystemExit(f"{args.ours} not found: run `cargo build --release --example "
                         "backbone_time --example fma_peak` first")
    torch.set_num_threads(args.threads)
    peaks = peak_gflops(args.peak)
    isas = args.isas.split(",") if args.isas else (list(peaks) or [None])
    peak = peaks.get(isas[0]) if isas[0] else None
    extra = isas[1:]  # further backends, timed as "posegnn-<isa>"
    times = {}  # (model, batch, impl) -> [ms per batch, one per round]
    gflop = {}
    with tempfile.TemporaryDirectory() as tmp:
        sessions = {}
        all_models = models(args.shared)
        for name, model in all_models.items():
            gflop[name] = flops(model) / 1e9
            onnx_path = os.path.join(tmp, f"{name}.onnx")
            torch.onnx.export(model, torch.randn(1, 3, 224, 224), onnx_path, dynamo=False,
                              input_names=["x"], output_names=["y"],
                              dynamic_axes={"x": {0: "n"}, "y": {0: "n"}}, opset_version=17)
            so = ort.SessionOptions()
            so.intra_op_num_threads = args.threads
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            sessions[name] = ort.InferenceSession(onnx_path, so, providers=["CPUExecutionProvider"])
        for r in range(args.rounds):
            for name, model in all_models.items():
                sess = sessions[name]
                for batch in (1, 8):
                    x = torch.randn(batch, 3, 224, 224)
                    xn = x.numpy()
                    reps = 20 if batch == 1 else 6
                    if name == "efficientnet_lite0":
                        reps *= 4
                    pt = st = bf = float("nan")
                    if not args.only_onnxruntime:
                        with torch.inference_mode():
                            pt = median_ms(lambda: model(x), 3, reps)
                    ox = median_ms(lambda: sess.run(None, {"x": xn}), 3, reps)
                    us = ours_ms(args.ours, args.shared, name, batch, reps, args.threads, "fast",
                                 isas[0])
                    for isa in extra:
                        ms = ours_ms(args.ours, args.shared, name, batch, reps, args.threads,
                                     "fast", isa)
                        times.setdefault((name, batch, f"posegnn-{isa}"), []).append(ms)
                    if not args.only_onnxruntime:
                        st = ours_ms(args.ours, args.shared, name, batch, reps, args.threads,
                                     "stock")
                    if (not args.only_onnxruntime or args.bf16) and isas[0] in ("avx512", None):
                        bf = ours_ms(args.ours, args.shared, name, batch, reps, args.threads,
                                     "bf16", isas[0])
                    for impl, ms in (("pytorch", pt), ("onnxruntime", ox), ("posegnn", us),
                                     ("candle-matmul", st), ("posegnn-bf16", bf)):
                        times.setdefault((name, batch, impl), []).append(ms)
                    print(f"round {r + 1} {name}/batch{batch}: posegnn {us / batch:.2f}, "
                          f"bf16 {bf / batch:.2f}, candle matmul {st / batch:.2f}, "
                          f"onnxruntime {ox / batch:.2f}, PyTorch {pt / batch:.2f} ms/image, "
                          f"posegnn / onnxruntime {us / ox:.2f}x", flush=True)
    rows = []
    print()
    print("| model | batch | posegnn ms/image | posegnn, candle matmul | PyTorch | onnxruntime | floor | "
          "posegnn / onnxruntime | posegnn / PyTorch | posegnn bf16 (opt-in) | bf16 / onnxruntime |"
          + "".join(f" posegnn POSEGNN_ISA={i} (/ onnxruntime) |" for i in extra))
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |" + " --- |" * len(extra))
    for name in gflop:
        for batch in (1, 8):
            med = {impl: statistics.median(times[(name, batch, impl)]) / batch
                   for impl in ("posegnn", "candle-matmul", "pytorch", "onnxruntime",
                                "posegnn-bf16") + tuple(f"posegnn-{i}" for i in extra)}
            floor = gflop[name] / peak * 1e3 if peak else None
            for impl, ms in med.items():
                if math.isnan(ms):
                    continue  # not timed (--only-onnxruntime)
                rows.append({"model": name, "batch": batch, "impl": impl,
                             "ms_per_image": round(ms, 2),
                             "rounds": [round(t / batch, 2) for t in times[(name, batch, impl)]]})
            fl = f"{floor:.1f}" if floor else "-"
            print(f"| {name} | {batch} | {med['posegnn']:.2f} | {med['candle-matmul']:.2f} | "
                  f"{med['pytorch']:.2f} | {med['onnxruntime']:.2f} | {fl} | "
                  f"{med['posegnn'] / med['onnxruntime']:.2f}x | {med['posegnn'] / med['pytorch']:.2f}x | "
                  f"{med['posegnn-bf16']:.2f} | {med['posegnn-bf16'] / med['onnxruntime']:.2f}x |"
                  + "".join(f" POSEGNN_ISA={i}: {med[f'posegnn-{i}']:.2f} "
                            f"({med[f'posegnn-{i}'] / med['onnxruntime']:.2f}x) |" for i in extra))
    print(f"\n{args.threads} threads, {args.rounds} rounds (medians); GFLOP per image: "
          + ", ".join(f"{n} {g:.2f}" for n, g in gflop.items())
          + (f"; fp32 peak {peak:.0f} GFLOP/s on {isas[0]} (examples/fma_peak)" if peak else "")
          + "".join(f", {i} {g:.0f}" for i, g in peaks.items() if i != isas[0]))
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(l.split(":", 1)[1].strip() for l in f if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    info = {"cpu": cpu, "threads": args.threads, "isas": isas,
            "rounds": args.rounds, "peak_gflops": peak, "peaks_gflops": peaks,
            "gflop_per_image": gflop,
            "torch": torch.__version__, "onnxruntime": ort.__version__, "rows": rows}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(info, f, indent=1)


if __name__ == "__main__":
    main()
