// Validates the Gateway API resources of a rendered deployment (a JSON array written by
// manifests.py split) against the JSON Schemas that @kubernetes-models/gateway-api ships,
// compiled (ajv), for every kind of gateway.networking.k8s.io. Usage:
//   node validate-crds.mjs NODE_MODULES_DIR RESOURCES.json
//
// Those schemas come from the Gateway API's Go types (both release channels: a field of the
// experimental channel passes) and do not say additionalProperties: false, so on their own they
// accept any unknown field, which the API server would prune or, under strict field validation,
// refuse. Strictness is added here: each object is validated through a Proxy that records the
// properties the validator reads (a compiled validator reads every property its schema
// defines, and lists the keys of a map-typed object such as labels), and a property no
// validator read is an unknown field. The CRD's CEL rules (x-kubernetes-validations) are not in
// these schemas: manifests.py check repeats the ones a GRPCRoute here can break.
import { existsSync } from "node:fs";
import { readFile } from "node:fs/promises";
import { join } from "node:path";
import { pathToFileURL } from "node:url";

const [nodeModules, resourcesPath] = process.argv.slice(2);
if (!nodeModules || !resourcesPath) {
  console.error("usage: validate-crds.mjs NODE_MODULES_DIR RESOURCES.json");
  process.exit(2);
}
const resources = JSON.parse(await readFile(resourcesPath, "utf8"));
const schemas = join(nodeModules, "@kubernetes-models", "gateway-api", "_schemas");

// Records, per object, the properties read; listed: objects whose keys were enumerated (maps).
function tracked(value, read, listed, proxies) {
  if (value === null || typeof value !== "object") return value;
  if (proxies.has(value)) return proxies.get(value);
  const proxy = new Proxy(value, {
    get(target, key, receiver) {
      if (typeof key === "string") {
        if (!read.has(target)) read.set(target, new Set());
        read.get(target).add(key);
      }
      return tracked(Reflect.get(target, key, receiver), read, listed, proxies);
    },
    has(target, key) {
      if (typeof key === "string") {
        if (!read.has(target)) read.set(target, new Set());
        read.get(target).add(key);
      }
      return Reflect.has(target, key);
    },
    ownKeys(target) {
      listed.add(target);
      return Reflect.ownKeys(target);
    },
  });
  proxies.set(value, proxy);
  return proxy;
}

function unknownFields(value, read, listed, path, out) {
  if (value === null || typeof value !== "object") return;
  if (Array.isArray(value)) {
    value.forEach((item, i) => unknownFields(item, read, listed, `${path}/${i}`, out));
    return;
  }
  const known = read.get(value) ?? new Set();
  for (const [key, child] of Object.entries(value)) {
    if (!listed.has(value) && !known.has(key)) {
      out.push(`${path}/${key}: unknown field`);
      continue;
    }
    unknownFields(child, read, listed, `${path}/${key}`, out);
  }
}

let failed = 0;
for (const resource of resources) {
  const { apiVersion = "", kind = "" } = resource;
  const name = `${kind}/${resource.metadata?.name ?? "?"}`;
  const [group, version] = apiVersion.split("/");
  // IoK8sSigsGatewayApiApisV1GRPCRoute.js for gateway.networking.k8s.io/v1 GRPCRoute.
  const module = join(
    schemas,
    `IoK8sSigsGatewayApiApis${(version ?? "").replace(/^v/, "V")}${kind}.js`,
  );
  if (group !== "gateway.networking.k8s.io" || !version || !existsSync(module)) {
    console.error(`validate-crds: ${name} (${apiVersion}): no schema`);
    failed = 1;
    continue;
  }
  const { validate } = await import(pathToFileURL(module).href);
  const read = new WeakMap();
  const listed = new WeakSet();
  const problems = [];
  if (!validate(tracked(resource, read, listed, new WeakMap()))) {
    for (const e of validate.errors ?? []) {
      problems.push(`${e.instancePath || "/"}: ${e.keyword} ${JSON.stringify(e.params)}`);
    }
  }
  unknownFields(resource, read, listed, "", problems);
  if (problems.length > 0) {
    failed = 1;
    for (const p of problems) console.error(`validate-crds: ${name}: ${p}`);
  } else {
    console.log(`validate-crds: ${name} (${apiVersion}) valid`);
  }
}
process.exit(failed);
