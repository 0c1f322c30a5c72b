"""Checks docker-compose.yml against the Compose specification's JSON schema as Debian's
docker-compose ships it (compose/config/compose_spec.json; that copy predates the top-level
`name`, which the current specification has, so `name` is accepted beside it), and what the
deployment needs: a healthcheck on every long-running service, no MinIO image, the models
folder mounted into the workers, and every file the services mount or build from.

    python3 compose-check.py docker-compose.yml

Prints what is wrong and exits 1, or prints "ok".
"""
import json
import pathlib
import sys

import jsonschema
import yaml

SCHEMA = pathlib.Path("/usr/lib/python3/dist-packages/compose/config/compose_spec.json")


def main(path):
    compose_file = pathlib.Path(path)
    root = compose_file.parent
    if not SCHEMA.is_file():
        print(f"{SCHEMA} not found: run scripts/setup.sh (Debian package docker-compose)")
        return 1
    schema = json.loads(SCHEMA.read_text())
    schema["properties"]["name"] = {"type": "string"}
    doc = yaml.safe_load(compose_file.read_text())
    problems = [
        f"{'/'.join(map(str, e.path)) or '(top)'}: {e.message}"
        for e in jsonschema.Draft7Validator(schema).iter_errors(doc)
    ]
    for name, service in doc.get("services", {}).items():
        image = str(service.get("image", ""))
        if image.startswith("minio/"):
            problems.append(f"{name}: {image} is no longer published")
        one_shot = service.get("restart") == "no"
        if not one_shot and "healthcheck" not in service:
            problems.append(f"{name}: no healthcheck")
        for volume in service.get("volumes", []):
            source = str(volume).split(":")[0]
            if source.startswith(".") and not (root / source).exists():
                problems.append(f"{name}: mounts {source}, which does not exist")
        build = service.get("build")
        if isinstance(build, dict) and not (root / build.get("context", ".") / build["dockerfile"]).is_file():
            problems.append(f"{name}: no {build['dockerfile']}")
    worker = doc.get("services", {}).get("worker", {})
    if not any(":/models" in str(v) for v in worker.get("volumes", [])):
        problems.append("worker: the models folder is not mounted")
    for problem in problems:
        print(problem)
    if not problems:
        print("ok")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
