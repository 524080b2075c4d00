"""Checks of rendered deployment manifests that no schema makes, for .ci/check-deploy.

  manifests.py split RENDERED.yaml CORE.yaml CRDS.json
      Kubernetes' own kinds to CORE.yaml (for kubernetes-validate), the Gateway API's custom
      resources to CRDS.json (for validate-crds.mjs); prints the two counts.
  manifests.py check DIR=RENDERED.yaml [DIR=RENDERED.yaml ...]
      Each render on its own: the selectors, the reader / writer split, the GRPCRoute's backends,
      headers and the CEL rules of the GRPCRoute CRD that its JSON Schema lacks. Across the
      renders given (the base and each group overlay): no map id or group routed twice.

Exits 1 on any problem, naming the render and the resource.
"""

import re
import sys

import yaml

GATEWAY_GROUP = "gateway.networking.k8s.io"
MAP_HEADER = "x-posegnn-map"
GROUP_HEADER = "x-posegnn-group"
ADMIN_SERVICE = "posegnn.v1.Admin"
GROUP_LABEL = "app.kubernetes.io/instance"
# The GRPCRoute CRD's CEL rules (Gateway API v1.1 and later) for an Exact method match.
EXACT_SERVICE = re.compile(r"(?i)^\.?[a-z_][a-z_0-9]*(\.[a-z_][a-z_0-9]*)*$")
EXACT_METHOD = re.compile(r"^[A-Za-z_][A-Za-z_0-9]*$")
MAX_MATCHES_PER_ROUTE = 128

problems = []


def problem(render, what, message):
    problems.append(f"{render}: {what}: {message}")


def load(path):
    with open(path, encoding="utf-8") as f:
        return [d for d in yaml.safe_load_all(f) if d]


def is_crd(doc):
    return doc.get("apiVersion", "").split("/")[0] == GATEWAY_GROUP


def split(rendered, core_path, crds_path):
    import json

    docs = load(rendered)
    core = [d for d in docs if not is_crd(d)]
    crds = [d for d in docs if is_crd(d)]
    with open(core_path, "w", encoding="utf-8") as f:
        yaml.safe_dump_all(core, f, sort_keys=False)
    with open(crds_path, "w", encoding="utf-8") as f:
        json.dump(crds, f)
    print(f"{len(core)} {len(crds)}")


def selects(selector, labels):
    """A matchLabels-style selector (a dict) selects labels; an empty one selects nothing here."""
    return bool(selector) and all(labels.get(k) == v for k, v in selector.items())


def env_of(container, configmaps):
    """The container's environment as the kubelet builds it: envFrom, then env over it."""
    env = {}
    for source in container.get("envFrom", []):
        ref = source.get("configMapRef", {}).get("name")
        if ref is not None:
            env.update(configmaps.get(ref, {}))
    for var in container.get("env", []):
        env[var["name"]] = var.get("value", var.get("valueFrom"))
    return env


def maps_claim(deployment):
    """The claim behind the server container's /models mount, or None."""
    pod = deployment["spec"]["template"]["spec"]
    volumes = {v["name"]: v for v in pod.get("volumes", [])}
    for c in pod["containers"]:
        for m in c.get("volumeMounts", []) if c["name"] == "server" else []:
            if m["mountPath"] == "/models":
                return volumes.get(m["name"], {}).get("persistentVolumeClaim", {}).get("claimName")
    return None


def check(render, docs):
    """Problems of one render; returns {map id: route} and the group header values it routes."""
    by_kind = {}
    for d in docs:
        by_kind.setdefault(d["kind"], []).append(d)
    name = lambda d: d["metadata"]["name"]  # noqa: E731
    configmaps = {name(c): c.get("data", {}) for c in by_kind.get("ConfigMap", [])}
    deployments = by_kind.get("Deployment", [])
    services = {name(s): s for s in by_kind.get("Service", [])}
    pod_labels = {name(d): d["spec"]["template"]["metadata"].get("labels", {}) for d in deployments}

    def selected(selector):
        return [n for n, labels in pod_labels.items() if selects(selector, labels)]

    # Workloads: readers or the writer, by POSEGNN_READ_ONLY as the pod will see it.
    role = {}
    for d in deployments:
        what = f"Deployment/{name(d)}"
        spec = d["spec"]
        if not selects(spec["selector"].get("matchLabels", {}), pod_labels[name(d)]):
            problem(render, what, "its selector does not select its own pod template")
        if len(selected(spec["selector"].get("matchLabels", {}))) > 1:
            problem(render, what, "its selector also selects another Deployment's pods")
        pod = spec["template"]["spec"]
        server = next((c for c in pod["containers"] if c["name"] == "server"), None)
        if server is None:
            problem(render, what, "no container named server")
            continue
        env = env_of(server, configmaps)
        read_only = str(env.get("POSEGNN_READ_ONLY", "false")).lower() == "true"
        role[name(d)] = "reader" if read_only else "writer"
        models = [m for m in server.get("volumeMounts", []) if m["mountPath"] == "/models"]
        if read_only:
            if any(not m.get("readOnly") for m in server.get("volumeMounts", [])):
                problem(render, what, "a reader (POSEGNN_READ_ONLY=true) with a writable mount")
        else:
            if spec.get("replicas") != 1:
                problem(render, what, "a writer needs replicas: 1")
            if spec.get("strategy", {}).get("type") != "Recreate":
                problem(render, what, "a writer needs strategy Recreate (no two in a rollout)")
            if not models or any(m.get("readOnly") for m in models):
                problem(render, what, "a writer with /models mounted read-only")
            instance = env.get("POSEGNN_INSTANCE")
            if not (isinstance(instance, dict) and
                    instance.get("fieldRef", {}).get("fieldPath") == "metadata.name"):
                problem(render, what, "a writer needs POSEGNN_INSTANCE from metadata.name")
        for c in pod.get("topologySpreadConstraints", []):
            spread = selected(c.get("labelSelector", {}).get("matchLabels", {}))
            if spread != [name(d)]:
                problem(render, what, f"its topology spread counts the pods of {spread}")
    writers = [n for n, r in role.items() if r == "writer"]
    if len(writers) > 1:
        problem(render, "Deployments", f"more than one writer: {writers}")
    # The readers follow the writer's commits only on the same volume, which the writer writes
    # while readers on other nodes read it.
    claims = {name(d): claim for d in deployments if (claim := maps_claim(d)) is not None}
    if writers and len({claims.get(n) for n in role}) != 1:
        problem(render, "Deployments", f"readers and writer mount different maps claims: {claims}")
    pvcs = {name(c): c for c in by_kind.get("PersistentVolumeClaim", [])}
    for claim in set(claims.values()) if writers else ():
        modes = pvcs.get(claim, {}).get("spec", {}).get("accessModes", [])
        if claim in pvcs and "ReadWriteMany" not in modes:
            problem(render, f"PersistentVolumeClaim/{claim}",
                    f"shared by the writer and the readers but {modes}, not ReadWriteMany")

    for s in services.values():
        pods = selected(s["spec"].get("selector", {}))
        if len(pods) != 1:
            problem(render, f"Service/{name(s)}", f"selects the pods of {pods}, not of one")
    for p in by_kind.get("PodDisruptionBudget", []):
        pods = selected(p["spec"]["selector"].get("matchLabels", {}))
        if len(pods) != 1 or role.get(pods[0]) != "reader":
            problem(render, f"PodDisruptionBudget/{name(p)}", f"covers {pods}, not one reader")
    for h in by_kind.get("HorizontalPodAutoscaler", []):
        target = h["spec"]["scaleTargetRef"]
        if target.get("kind") != "Deployment" or role.get(target.get("name")) != "reader":
            problem(render, f"HorizontalPodAutoscaler/{name(h)}",
                    f"scales {target.get('name')}, not a reader Deployment")

    routed_maps, routed_groups = {}, set()
    for r in by_kind.get("GRPCRoute", []):
        what = f"GRPCRoute/{name(r)}"
        group = r["metadata"].get("labels", {}).get(GROUP_LABEL)
        rules = r["spec"].get("rules", [])
        if sum(len(rule.get("matches", [])) for rule in rules) > MAX_MATCHES_PER_ROUTE:
            problem(render, what, f"more than {MAX_MATCHES_PER_ROUTE} matches in all (CEL rule)")
        maps_by_role = {"reader": set(), "writer": set()}
        for i, rule in enumerate(rules):
            where = f"{what} rules[{i}]"
            # No matches (or an empty list) match every request: not Admin calls alone.
            admin = {(m.get("method") or {}).get("service") == ADMIN_SERVICE
                     for m in rule.get("matches") or [{}]}
            if len(admin) != 1:
                problem(render, where, "mixes Admin matches with others (one backend for both)")
                continue
            want = "writer" if admin.pop() else "reader"
            for j, match in enumerate(rule.get("matches", [])):
                at = f"{where} matches[{j}]"
                method = match.get("method")
                if method is not None:
                    service, call = method.get("service"), method.get("method")
                    if service is None and call is None:
                        problem(render, at, "method names neither service nor method")
                    if method.get("type", "Exact") == "Exact":
                        if service is not None and not EXACT_SERVICE.match(service):
                            problem(render, at, f"not a service name: {service!r}")
                        if call is not None and not EXACT_METHOD.match(call):
                            problem(render, at, f"not a method name: {call!r}")
                headers = match.get("headers", [])
                names = [h["name"].lower() for h in headers]
                if len(set(names)) != len(names):
                    problem(render, at, "a header named twice")
                for h in headers:
                    value = h.get("value")
                    if h["name"].lower() == MAP_HEADER:
                        maps_by_role[want].add(value)
                        routed_maps[value] = what
                    elif h["name"].lower() == GROUP_HEADER:
                        routed_groups.add(value)
                        if group is not None and value != group:
                            problem(render, at, f"{GROUP_HEADER}: {value} in the route of {group}")
                    else:
                        problem(render, at, f"matches header {h['name']}, which no client sends "
                                f"({MAP_HEADER}, {GROUP_HEADER})")
            for ref in rule.get("backendRefs", []):
                target = f"{ref.get('kind', 'Service')}/{ref['name']}"
                if ref.get("kind", "Service") != "Service" or ref.get("group", "") != "":
                    problem(render, where, f"backend {target} is not a Service")
                    continue
                namespace = r["metadata"].get("namespace")
                if ref.get("namespace", namespace) != namespace:
                    problem(render, where, f"backend {target} in another namespace")
                s = services.get(ref["name"])
                if s is None:
                    problem(render, where, f"backend {target} is not rendered here")
                    continue
                if ref.get("port") not in [p["port"] for p in s["spec"]["ports"]]:
                    problem(render, where, f"backend {target} has no port {ref.get('port')}")
                pods = selected(s["spec"].get("selector", {}))
                if [role.get(p) for p in pods] != [want]:
                    problem(render, where, f"{'Admin' if want == 'writer' else 'other'} calls to "
                            f"{target}, whose pods are {[role.get(p) for p in pods]}, not {want}")
        if maps_by_role["reader"] != maps_by_role["writer"]:
            problem(render, what, "maps routed to the readers and to the writer differ: "
                    f"{sorted(maps_by_role['reader'] ^ maps_by_role['writer'])}")
    return routed_maps, routed_groups


def main(argv):
    if len(argv) == 4 and argv[0] == "split":
        split(*argv[1:])
        return 0
    if len(argv) >= 2 and argv[0] == "check":
        owner_of_map, owner_of_group = {}, {}
        for arg in argv[1:]:
            render, _, path = arg.rpartition("=")
            render = render or path
            before = len(problems)
            maps, groups = check(render, load(path))
            if len(problems) == before:
                print(f"check-deploy: {render}: selectors, readers and writer, route checked "
                      f"({len(maps)} map ids, {len(groups)} group headers routed)")
            for m in maps:
                if m in owner_of_map:
                    problem(render, f"{MAP_HEADER}: {m}", f"also routed by {owner_of_map[m]}")
                owner_of_map[m] = render
            for g in groups:
                if g in owner_of_group:
                    problem(render, f"{GROUP_HEADER}: {g}", f"also routed by {owner_of_group[g]}")
                owner_of_group[g] = render
        for p in problems:
            print(f"check-deploy: {p}", file=sys.stderr)
        return 1 if problems else 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
