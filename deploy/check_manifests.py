"""Consistency checks of deploy/compose.yaml, deploy/stack.yaml and deploy/k8s/*.yaml that
schemas cannot express.

Usage: python3 deploy/check_manifests.py   (exit 1 and a list of problems on failure)
"""

import pathlib
import sys

import yaml

DEPLOY = pathlib.Path(__file__).resolve().parent
SERVICES = ("replay", "learner", "actor")
# The roles whose tokens each service holds: replay accepts them all, the others hold their own.
ROLE_TOKENS = {"replay": ("actor", "learner", "operator"), "learner": ("learner",), "actor": ("actor",)}


def role_token_vars(names, suffix=""):
    """The LUNAR_GRASP_<ROLE>_TOKEN<suffix> variables among `names`, as sorted role names."""
    roles = ("actor", "evaluator", "learner", "operator")
    return sorted(r for r in roles if f"LUNAR_GRASP_{r.upper()}_TOKEN{suffix}" in names)


def load_k8s():
    docs = []
    kustomization = yaml.safe_load((DEPLOY / "k8s/kustomization.yaml").read_text())
    for name in kustomization["resources"]:
        docs += [d for d in yaml.safe_load_all((DEPLOY / "k8s" / name).read_text()) if d]
    return kustomization, docs


def check_k8s(kustomization, docs, compose, problems):
    by_kind = {}
    for d in docs:
        by_kind.setdefault(d["kind"], {})[d["metadata"]["name"]] = d
    images = {i["name"] for i in kustomization.get("images", [])}
    workloads = {**by_kind.get("Deployment", {}), **by_kind.get("StatefulSet", {})}
    for name, w in workloads.items():
        spec = w["spec"]
        pod = spec["template"]
        selector = spec["selector"]["matchLabels"]
        labels = pod["metadata"]["labels"]
        if any(labels.get(k) != v for k, v in selector.items()):
            problems.append(f"{name}: selector {selector} does not match pod labels {labels}")
        if w["kind"] == "StatefulSet" and spec["serviceName"] not in by_kind.get("Service", {}):
            problems.append(f"{name}: serviceName {spec['serviceName']} is no Service")
        claims = {c["metadata"]["name"] for c in spec.get("volumeClaimTemplates", [])}
        volumes = claims | {v["name"] for v in pod["spec"].get("volumes", [])}
        for c in pod["spec"]["containers"]:
            if c["image"] not in images:
                problems.append(f"{name}: image {c['image']} not listed in kustomization images")
            for m in c.get("volumeMounts", []):
                if m["name"] not in volumes:
                    problems.append(f"{name}: mounts undeclared volume {m['name']}")
            # The same command line as the compose service but for transport (gRPC only) and run id.
            def same(args):
                return [a for a in args if not a.startswith(("--transport", "--run-id"))]
            want, have = same(compose["services"][name]["command"]), same(c["args"])
            if want != have:
                problems.append(f"{name}: args {have} differ from compose.yaml's {want}")
            if "--transport=grpc" not in c["args"]:
                problems.append(f"{name}: must use --transport=grpc across hosts")
            env = {e["name"]: e for e in c.get("env", [])}
            if role_token_vars(env) != sorted(ROLE_TOKENS[name]):
                problems.append(f"{name}: role tokens {role_token_vars(env)} must be {sorted(ROLE_TOKENS[name])}")
            for r in role_token_vars(env):
                ref = env[f"LUNAR_GRASP_{r.upper()}_TOKEN"].get("valueFrom", {}).get("secretKeyRef", {})
                if ref.get("name") != f"lunar-grasp-{r}-token":
                    problems.append(f"{name}: the {r} token must come from the secret lunar-grasp-{r}-token")
    for name, svc in by_kind.get("Service", {}).items():
        pods = [w for w in workloads.values()
                if all(w["spec"]["template"]["metadata"]["labels"].get(k) == v
                       for k, v in svc["spec"]["selector"].items())]
        if not pods:
            problems.append(f"Service {name}: selector matches no workload")
        port_names = {p.get("name") for w in pods for c in w["spec"]["template"]["spec"]["containers"]
                      for p in c.get("ports", [])}
        for p in svc["spec"].get("ports", []):
            if isinstance(p["targetPort"], str) and p["targetPort"] not in port_names:
                problems.append(f"Service {name}: targetPort {p['targetPort']} is no container port")


def check_compose(compose, problems):
    for name in SERVICES:
        svc = compose["services"].get(name)
        if svc is None:
            problems.append(f"compose: no service {name}")
            continue
        if name != "replay" and svc.get("ipc") != "service:replay":
            problems.append(f"compose {name}: must join replay's IPC namespace (ipc: service:replay)")
        if "healthcheck" not in svc:
            problems.append(f"compose {name}: no healthcheck")
        mounts = {str(v).split(":")[1] for v in svc.get("volumes", [])}
        if "/tmp/iceoryx2" not in mounts:
            problems.append(f"compose {name}: /tmp/iceoryx2 is not the shared iceoryx2 volume")
        for p in svc.get("ports", []):
            if not str(p).startswith("127.0.0.1:"):
                problems.append(f"compose {name}: port {p} is not bound to loopback")
        env = svc.get("environment", {})
        if role_token_vars(env) != sorted(ROLE_TOKENS[name]):
            problems.append(f"compose {name}: role tokens {role_token_vars(env)} must be {sorted(ROLE_TOKENS[name])}")
    actor = compose["services"]["actor"]
    if "container_name" in actor or actor.get("ports"):
        problems.append("compose actor: container_name or host ports prevent --scale")
    if compose["services"]["replay"].get("ipc") != "shareable":
        problems.append("compose replay: ipc must be shareable")


def check_stack(stack, compose, problems):
    """The Swarm stack runs the compose commands over gRPC, each service with a healthcheck,
    its role's token secret (only replay holds them all) and a restart policy."""
    for name in SERVICES:
        svc = stack["services"].get(name)
        if svc is None:
            problems.append(f"stack: no service {name}")
            continue

        def same(args):
            return [a for a in args if not a.startswith("--transport")]
        want, have = same(compose["services"][name]["command"]), same(svc["command"])
        if want != have:
            problems.append(f"stack {name}: command {have} differs from compose.yaml's {want}")
        if "--transport=grpc" not in svc["command"]:
            problems.append(f"stack {name}: Swarm services share no IPC namespace: --transport=grpc")
        if "healthcheck" not in svc:
            problems.append(f"stack {name}: no healthcheck")
        want = sorted(f"lg_{r}_token" for r in ROLE_TOKENS[name])
        if sorted(svc.get("secrets", [])) != want:
            problems.append(f"stack {name}: secrets {svc.get('secrets')} must be exactly {want}")
        env = svc.get("environment", {})
        if role_token_vars(env, "_FILE") != sorted(ROLE_TOKENS[name]):
            problems.append(f"stack {name}: role token files {role_token_vars(env, '_FILE')} must be {sorted(ROLE_TOKENS[name])}")
        if svc.get("deploy", {}).get("restart_policy", {}).get("condition") != "any":
            problems.append(f"stack {name}: restart_policy.condition must be any")
    if "LG_ACTOR_ID" not in stack["services"]["actor"].get("environment", {}):
        problems.append("stack actor: LG_ACTOR_ID must come from the task slot")


def main():
    problems = []
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    check_compose(compose, problems)
    check_stack(yaml.safe_load((DEPLOY / "stack.yaml").read_text()), compose, problems)
    check_k8s(*load_k8s(), compose, problems)
    for p in problems:
        print(f"check_manifests: {p}", file=sys.stderr)
    print(f"check_manifests: {'FAILED' if problems else 'ok'} ({len(problems)} problems)")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
