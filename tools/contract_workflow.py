"""A workflow through the Python client generated from openapi/openapi.json (issue 20).

Run by scripts/contract.sh against a running service with an API key: it calls every
operation of the document at least once through the generated, typed functions (a CSV upload
as a file and the SVG figure included) and checks each answer's status and a few of its
values. Exits 1 at the first surprise, printing what was called and what came back; prints the
operations it did not reach otherwise (none is expected).

    PYTHONPATH=target/contract/client python tools/contract_workflow.py --url URL --key KEY
"""

import argparse
import io
import json
import pathlib
import sys
import time

from jouleplan_client import AuthenticatedClient, Client
from jouleplan_client import models as m
from jouleplan_client.api.cycles import (
    create_cycle,
    cycle_plot,
    cycle_samples,
    delete_cycle,
    get_cycle,
    list_cycles,
)
from jouleplan_client.api.datasets import (
    delete_dataset,
    get_dataset,
    get_dataset_content,
    list_datasets,
    train_dataset,
    upload_dataset,
)
from jouleplan_client.api.dynamics import predict, simulate
from jouleplan_client.api.jobs import cancel_job, delete_job, get_job, job_events, list_jobs
from jouleplan_client.api.kinematics import fk, ik
from jouleplan_client.api.models import (
    activate_model,
    delete_model,
    export_model,
    get_model,
    import_model,
    list_models,
)
from jouleplan_client.api.ops import healthz, metrics, readyz
from jouleplan_client.api.plans import (
    create_plan,
    create_plan_batch,
    delete_plan,
    get_plan,
    list_plans,
    plan_plot,
    plan_samples,
)
from jouleplan_client.api.robots import (
    create_robot,
    delete_robot,
    get_robot,
    list_robots,
    replace_robot,
)
from jouleplan_client.types import File

ROOT = pathlib.Path(__file__).resolve().parent.parent
REF = "food-robot-6dof"
ARM = "contract-arm"
START = [0.0, 0.2, -0.8, -0.5, 0.3, -1.0]
GOAL = [1.2, 1.0, 0.0, 0.6, 1.2, 1.5]
FAST = {"population": 8, "iterations": 5}

called = set()


def call(operation, *args, expect, **kwargs):
    """Calls `operation.sync_detailed`, checks the status, returns the parsed answer."""
    name = operation.__name__.rsplit(".", 1)[-1]
    called.add(name)
    response = operation.sync_detailed(*args, **kwargs)
    status = int(response.status_code)
    if status != expect:
        print(f"FAIL {name}: expected {expect}, got {status}: {response.content[:600]!r}")
        sys.exit(1)
    print(f"ok   {name} -> {status}")
    return response.parsed


def check(condition, what):
    if not condition:
        print(f"FAIL {what}")
        sys.exit(1)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--url", required=True)
    parser.add_argument("--key", required=True)
    args = parser.parse_args()
    anonymous = Client(base_url=args.url, timeout=60.0)
    client = AuthenticatedClient(base_url=args.url, token=args.key, timeout=60.0)

    # Operations: open without a key.
    health = call(healthz, client=anonymous, expect=200)
    check(health.status == "ok", "healthz status")
    call(readyz, client=anonymous, expect=200)
    text = call(metrics, client=anonymous, expect=200)
    check("http_requests_total" in text, "metrics text")

    # /v1 needs the key on this server: 401 without it, typed as a problem.
    problem = call(list_robots, client=anonymous, expect=401)
    check(problem.status == 401, "401 problem")

    # Robots (the D-H offset is `d_m` in the typed model).
    reference = json.loads((ROOT / "fixtures/robots/food-robot-6dof.json").read_text())
    robots = call(list_robots, client=client, expect=200)
    check(any(r.id == REF for r in robots.robots), "reference robot listed")
    delete_robot.sync_detailed(ARM, client=client)  # a previous run's, if any
    created = call(
        create_robot,
        client=client,
        body=m.RobotBody.from_dict({"id": ARM, "robot": reference}),
        expect=201,
    )
    check(created.id == ARM, "created id")
    view = call(get_robot, ARM, client=client, expect=200)
    check(abs(view.robot.joints[0].d_m - reference["joints"][0]["d_m"]) < 1e-12, "d_m read")
    renamed = dict(reference, name="contract arm")
    call(
        replace_robot,
        ARM,
        client=client,
        body=m.RobotBody.from_dict({"robot": renamed}),
        expect=200,
    )

    # Models: export the reference model, import it on the new robot, activate, delete.
    listed = call(list_models, REF, client=client, expect=200)
    check(listed.active_version is not None, "reference robot has an active model")
    version = listed.active_version
    call(get_model, REF, version, client=client, expect=200)
    document = call(export_model, REF, version, client=client, expect=200)
    document = document.to_dict() if hasattr(document, "to_dict") else document
    imported = call(
        import_model,
        ARM,
        client=client,
        body=m.ImportModelBody.from_dict(document),
        expect=201,
    )
    call(activate_model, ARM, imported.version, client=client, expect=200)

    # Plans.
    plan_body = {"start": START, "goal": GOAL, "duration_s": 3.0, "optimizer": FAST}
    plan = call(
        create_plan,
        ARM,
        client=client,
        body=m.PlanBody.from_dict(dict(plan_body, control_period_s=0.01)),
        expect=200,
    )
    check(plan.energy_j > 0 and len(plan.polynomials) == 6, "plan document")
    plans = call(list_plans, ARM, client=client, limit=5, expect=200)
    check(any(p.id == plan.id for p in plans.plans), "plan listed")
    again = call(get_plan, ARM, plan.id, client=client, expect=200)
    check(again.id == plan.id, "plan read back")
    figure = call(plan_plot, ARM, plan.id, client=client, expect=200)
    svg = figure.payload.read() if hasattr(figure, "payload") else figure
    check(b"<svg" in svg[:400], f"SVG figure: {svg[:80]!r}")
    samples = call(
        plan_samples, ARM, plan.id, client=client, control_period_s=0.1, format_="csv", expect=200
    )
    check(samples.startswith("t,q1,") and len(samples.splitlines()) == 32, "plan samples CSV")
    batch = call(
        create_plan_batch,
        ARM,
        client=client,
        body=m.BatchBody.from_dict({"tasks": [plan_body, dict(plan_body, duration_s=0.2)]}),
        expect=200,
    )
    check(batch.succeeded == 1 and batch.failed == 1, "batch results")
    call(delete_plan, ARM, plan.id, client=client, expect=204)
    call(delete_model, ARM, imported.version, client=client, expect=204)

    # Cycles (known dynamics, two segments, a takt).
    cycle = call(
        create_cycle,
        REF,
        client=client,
        body=m.CycleBody.from_dict(
            {
                "waypoints": [{"q": START}, {"q": GOAL}, {"q": START}],
                "cycle_time_s": 7.0,
                "dynamics": "known",
                "optimizer": FAST,
            }
        ),
        expect=200,
    )
    # A typed cycle document: its members are attributes, its segments typed models.
    check(isinstance(cycle, m.CycleDocument), f"cycle typed: {type(cycle).__name__}")
    check(cycle.stored and cycle.dynamics == m.DynamicsChoice.KNOWN, "cycle stored, known")
    check(abs(cycle.cycle_time_s - 7.0) < 1e-9, "cycle takt")
    check(len(cycle.segments) == 2 and len(cycle.waypoints) == 3, "cycle segments")
    check(
        abs(sum(s.energy_j for s in cycle.segments) + sum(w.dwell_energy_j for w in cycle.waypoints)
            - cycle.energy_j) < 1e-6 * max(1.0, abs(cycle.energy_j)),
        "cycle energy is its segments' and dwells'",
    )
    cycle_id = cycle.id
    cycles = call(list_cycles, REF, client=client, expect=200)
    check(any(c.id == cycle_id for c in cycles.cycles), "cycle listed")
    again = call(get_cycle, REF, cycle_id, client=client, expect=200)
    check(again.id == cycle_id and again.energy_j == cycle.energy_j, "cycle read back")
    check(again.baselines.stop_optimal_split.energy_j > 0, "cycle baseline typed")
    text = call(
        cycle_samples, REF, cycle_id, client=client, control_period_s=0.5, format_="ndjson", expect=200
    )
    check(json.loads(text.splitlines()[0])["t"] == 0, "cycle samples NDJSON")
    figure = call(cycle_plot, REF, cycle_id, client=client, expect=200)
    svg = figure.payload.read() if hasattr(figure, "payload") else figure
    check(b"<svg" in svg[:400], f"cycle SVG figure: {svg[:80]!r}")
    call(delete_cycle, REF, cycle_id, client=client, expect=204)

    # Dynamics and kinematics.
    state = {"q": START, "qd": [0.0] * 6, "qdd": [0.0] * 6}
    torques = call(
        predict, REF, client=client, body=m.PredictBody.from_dict({"states": [state]}), expect=200
    )
    check(len(torques.tau[0]) == 6, "predicted torques")
    poses = call(fk, REF, client=client, body=m.FkBody.from_dict({"q": [START]}), expect=200)
    pose = poses.poses[0].to_dict()
    solutions = call(
        ik, REF, client=client, body=m.IkBody.from_dict({"pose": pose, "seed": START}), expect=200
    )
    check(len(solutions.solutions) >= 1, "ik solutions")
    csv = call(
        simulate,
        REF,
        client=client,
        body=m.SimulateBody.from_dict(
            {"samples": 200, "period_s": 0.05, "seed": 3, "format": "csv"}
        ),
        expect=200,
    )
    check(csv.startswith("t,") and len(csv.splitlines()) == 201, "simulated CSV")

    # Datasets: a CSV file upload (stored only), an upload that queues a long training job,
    # download, train (a second job, queued behind the first on the one worker), cancel both.
    def upload(**query):
        return upload_dataset.sync_detailed(
            REF,
            client=client,
            body=File(payload=io.BytesIO(csv.encode()), file_name="data.csv"),
            **query,
        )

    called.add("upload_dataset")
    stored = upload(train=False)
    check(int(stored.status_code) == 201, f"upload stored: {stored.content[:300]!r}")
    stored = stored.parsed
    check(stored.summary["samples"] == 200, "uploaded samples")
    long = upload(method=m.TrainingMethod.IWOA_RBF, preset=m.TrainingPreset.PAPER)
    check(int(long.status_code) == 202, f"upload queued: {long.content[:300]!r}")
    long = long.parsed
    print("ok   upload_dataset -> 201, 202")
    datasets = call(list_datasets, REF, client=client, expect=200)
    check(any(d.id == stored.id for d in datasets.datasets), "dataset listed")
    summary = call(get_dataset, REF, stored.id, client=client, expect=200)
    check(summary.format_ == "csv", "dataset format")
    content = call(
        get_dataset_content,
        REF,
        stored.id,
        client=client,
        format_=m.GetDatasetContentFormat.JSON,
        expect=200,
    )
    check(len(json.loads(content)["samples"]) == 200, "dataset content as JSON")
    job = call(
        train_dataset,
        REF,
        stored.id,
        client=client,
        body=m.TrainBody.from_dict({"method": "physical", "seed": 1, "activate": False}),
        expect=202,
    )
    jobs = call(list_jobs, client=client, robot_id=REF, expect=200)
    check(any(j.id == job.id for j in jobs.jobs), "job listed")
    call(get_job, job.id, client=client, expect=200)
    canceled = call(cancel_job, job.id, client=client, expect=200)
    check(canceled.status == m.JobStatus.CANCELED, "queued job canceled at once")
    events = call(job_events, job.id, client=client, expect=200)
    check("event: end" in events, "events of an ended job")
    called.add("delete_job")
    gone = delete_job.sync_detailed(long.id, client=client)
    check(int(gone.status_code) in (200, 202), f"delete_job: {gone.content[:300]!r}")
    print(f"ok   delete_job -> {int(gone.status_code)}")
    for _ in range(240):
        if get_job.sync(long.id, client=client).status == m.JobStatus.CANCELED:
            break
        time.sleep(0.5)
    else:
        check(False, "the long job did not stop within 120 s")
    call(delete_dataset, REF, stored.id, client=client, expect=204)
    call(delete_dataset, REF, long.dataset.id, client=client, expect=204)
    call(delete_robot, ARM, client=client, expect=204)
    call(delete_robot, ARM, client=client, expect=404)

    # Every operation of the document was called.
    spec = json.loads((ROOT / "openapi/openapi.json").read_text())
    operations = {
        op["operationId"] for item in spec["paths"].values() for op in item.values()
    }
    missing = sorted(operations - called)
    check(not missing, f"operations not called: {missing}")
    print(f"workflow passed: {len(called)} operations")


if __name__ == "__main__":
    main()
