"""onnxruntime's own time per convolution of ResNet50 (batch 1 unless told), from its node
profiler: the per-layer yardstick that BENCHMARKS.md sets ours against.

    python benches/peers/ort_layers.py [--threads 2] [--runs 60] [--batch 1]

Exports torchvision's ResNet50 (random weights: the arithmetic, not the values, is timed),
runs it `--runs` times with profiling on, drops the first ten runs as warm-up and prints, per
node, the median kernel time with the output shape and the GFLOP/s it implies, then the sums
per ResNet stage.
"""
import argparse, collections, json, os, statistics, tempfile

import onnxruntime as ort
import torch
import torchvision


def conv_flops(model):
    """2 * MACs of every Conv2d for a 224x224 input, by module name (`layer2.0.conv3`)."""
    flops = {}

    def hook(name):
        def record(m, _inp, out):
            k = m.in_channels // m.groups * m.kernel_size[0] * m.kernel_size[1]
            flops[name] = 2 * k * out.numel()
        return record

    handles = [m.register_forward_hook(hook(n)) for n, m in model.named_modules()
               if isinstance(m, torch.nn.Conv2d)]
    with torch.no_grad():
        model(torch.randn(1, 3, 224, 224))
    for h in handles:
        h.remove()
    return flops


def module_of(node):
    """The torchvision module behind an onnxruntime Conv node (its name is the fused output's:
    `/layer2/layer2.0/relu_1/Relu_output_0_nchwc` is layer2.0's conv2 with its ReLU)."""
    parts = node.strip("/").split("/")
    block = parts[1] + "." if parts[0].startswith("layer") else ""
    part = parts[2] if block else parts[0]
    name = {"relu": "conv1", "relu_1": "conv2", "conv3": "conv3",
            "downsample": "downsample.0"}.get(part)
    return block + name if name else None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--runs", type=int, default=60)
    ap.add_argument("--batch", type=int, default=1)
    args = ap.parse_args()
    model = torchvision.models.resnet50().eval()
    x = torch.randn(args.batch, 3, 224, 224)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "resnet50.onnx")
        torch.onnx.export(model, x, path, input_names=["x"], output_names=["y"],
                          opset_version=17, dynamo=False)
        so = ort.SessionOptions()
        so.intra_op_num_threads = args.threads
        so.enable_profiling = True
        so.profile_file_prefix = os.path.join(tmp, "ort")
        sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        for _ in range(args.runs):
            sess.run(None, {"x": x.numpy()})
        with open(sess.end_profiling()) as f:
            events = json.load(f)
    per_node = collections.defaultdict(list)
    meta = {}
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            name = e["name"][: -len("_kernel_time")]
            per_node[name].append(e["dur"])
            meta[name] = (e["args"].get("op_name"), e["args"].get("output_type_shape"))
    flops = conv_flops(model)
    stages = collections.Counter()
    total = 0.0
    for name, durs in per_node.items():
        us = statistics.median(durs[10:] or durs)
        op, shape = meta[name]
        total += us
        line = f"{us:7.0f} us  {op:18s} {name}  {shape}"
        f = flops.get(module_of(name) or "") if op == "Conv" else None
        if f:
            line += f"  {args.batch * f / us / 1e3:5.0f} GFLOP/s"
        stage = name.strip("/").split("/")[0]
        stages[stage if stage.startswith("layer") else "stem" if op == "Conv" else "other"] += us
        print(line)
    print(f"total {total / 1e3:.2f} ms over {len(per_node)} nodes, {args.threads} threads, "
          f"batch {args.batch}")
    print("per stage (ms):", {k: round(v / 1e3, 2) for k, v in stages.items()})


if __name__ == "__main__":
    main()
