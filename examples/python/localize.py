#!/usr/bin/env python3
"""Localize one image with a running posegnn-server, from Python.

The stubs are generated from ../../proto at start-up with grpcio-tools, so the client always
matches the proto it ships with:

    pip install -r examples/python/requirements.txt
    python3 examples/python/localize.py --addr 127.0.0.1:50051 --image frame.color.png

Prints the answer as one JSON object.
"""

import argparse
import atexit
import json
import pathlib
import shutil
import sys
import tempfile
import time

import grpc
from grpc_tools import protoc

PROTO_ROOT = pathlib.Path(__file__).resolve().parents[2] / "proto"


def load_stubs():
    """Generates posegnn/v1 stubs into a temporary directory and imports them."""
    out = tempfile.mkdtemp(prefix="posegnn-stubs-")
    atexit.register(shutil.rmtree, out, ignore_errors=True)
    proto = PROTO_ROOT / "posegnn" / "v1" / "relocalizer.proto"
    include = pathlib.Path(protoc.__file__).parent / "_proto"
    rc = protoc.main([
        "grpc_tools.protoc",
        f"-I{PROTO_ROOT}",
        f"-I{include}",
        f"--python_out={out}",
        f"--grpc_python_out={out}",
        str(proto),
    ])
    if rc != 0:
        sys.exit(f"protoc failed on {proto}")
    sys.path.insert(0, out)
    from posegnn.v1 import relocalizer_pb2, relocalizer_pb2_grpc  # noqa: E402

    return relocalizer_pb2, relocalizer_pb2_grpc


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--addr", default="127.0.0.1:50051")
    parser.add_argument("--image", required=True, type=pathlib.Path)
    parser.add_argument("--map-id", default="")
    parser.add_argument("--request-id", default="python-client")
    parser.add_argument("--timeout", type=float, default=30.0, help="seconds")
    parser.add_argument("--camera", help="the image's intrinsics as fx,fy,cx,cy (default: the map's)")
    parser.add_argument("--coarse", action="store_true", help="skip refinement: the coarse pose only")
    args = parser.parse_args()

    pb, pb_grpc = load_stubs()
    with grpc.insecure_channel(args.addr) as channel:
        grpc.channel_ready_future(channel).result(timeout=args.timeout)
        stub = pb_grpc.RelocalizerStub(channel)
        request = pb.LocalizeRequest(
            map_id=args.map_id,
            encoded=args.image.read_bytes(),
            request_id=args.request_id,
            capture_timestamp_ns=time.time_ns(),
            skip_refinement=args.coarse,
        )
        if args.camera:
            fx, fy, cx, cy = (float(v) for v in args.camera.split(","))
            request.camera.CopyFrom(pb.CameraIntrinsics(fx=fx, fy=fy, cx=cx, cy=cy))
        try:
            # x-posegnn-map: the header a gateway routes on (deploy/README.md); the server
            # refuses one that names another map than the request.
            metadata = [("x-posegnn-map", args.map_id)] if args.map_id else []
            r = stub.Localize(request, timeout=args.timeout, metadata=metadata)
        except grpc.RpcError as e:
            sys.exit(f"Localize failed: {e.code().name}: {e.details()}")
    p, q = r.pose.position, r.pose.orientation
    c = r.coarse_pose.position
    f = r.refinement
    print(json.dumps({
        "request_id": r.request_id,
        "map_id": r.map_id,
        "map_version": r.map_version,
        "position": [p.x, p.y, p.z],
        "orientation": [q.w, q.x, q.y, q.z],
        "status": pb.Confidence.Status.Name(r.confidence.status),
        "nearest_distance": r.confidence.nearest_distance,
        "neighbor_spread_m": r.confidence.neighbor_spread_m,
        "coarse_position": [c.x, c.y, c.z],
        "refinement": {
            "status": pb.Refinement.Status.Name(f.status),
            "message": f.message,
            "matches": f.matches,
            "inliers": f.inliers,
            "inlier_ratio": f.inlier_ratio,
            "reprojection_rms_px": f.reprojection_rms_px,
            "images_matched": list(f.images_matched),
            "passes": f.passes,
            # True when `position` is the unverified geometric pose, not the coarse one.
            "unverified_served": f.unverified_served,
            # The pose's distance to the map's nearest view (m + deg / 100); None without a pose.
            "view_distance_m": f.view_distance_m if f.HasField("view_distance_m") else None,
        },
        # Row-major 6x6, ROS PoseWithCovariance order: x, y, z, rotation about X, Y, Z.
        "pose_covariance": list(r.pose_covariance),
        "position_sigma_m": [r.pose_covariance[7 * i] ** 0.5 for i in range(3)] if len(r.pose_covariance) == 36 else [],
        "total_us": r.timing.total_us,
        "keypoints_us": r.timing.keypoints_us,
        "matching_us": r.timing.matching_us,
        "pose_us": r.timing.pose_us,
    }))


if __name__ == "__main__":
    main()
