"""CLI commands of the planning capability (registered by ugm.cli): ``ugm plan valve`` and ``ugm bench plan``."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import console, progress, write_json

plan_app = typer.Typer(help="Plan constrained motions on real robot models (the valve task).", no_args_is_help=True)


def valve_spec_from_template(template_name="valve", *, pregrasp_offset_m: float = 0.10):
    """The :class:`planning.tasks.valve.ValveSpec` of an alignment template (its ``grasp_<i>`` frames and
    ``params["rim_radius_m"]``); ``template_name`` is a name or file for ``get_template``, or a loaded
    ``Template``. Planning itself never imports alignment; this is the bridge."""
    from alignment.templates import Template, get_template
    from planning.tasks.valve import ValveSpec

    t = template_name if isinstance(template_name, Template) else get_template(template_name)
    if "rim_radius_m" not in t.params:
        raise ValueError(f"template '{t.name}' has no rim_radius_m parameter: not a valve")
    return ValveSpec.from_frames(t.frames, float(t.params["rim_radius_m"]), pregrasp_offset_m=pregrasp_offset_m)


def _read_pose(path: Path, what: str):
    from geometry import read_pose_file

    return read_pose_file(path)


@plan_app.command("valve")
def plan_valve_cmd(
    ctx: typer.Context,
    valve_pose: Path = typer.Option(
        ..., "--valve-pose", help="Pose file of T_base_valve (or T_cam_valve with --T-base-cam)."
    ),
    out: Path = typer.Option(..., "--out", help="Output folder (plan.json, plan.png, plan_bag/, config.yaml)."),
    robot: str | None = typer.Option(None, "--robot", help="panda | ur5 | xarm7 | pr2 | a URDF path."),
    turn_deg: float | None = typer.Option(None, "--turn-deg", help="Turn about the valve +z (right-hand rule)."),
    scene: Path | None = typer.Option(None, "--scene", help="Scene cloud file (any format ugm reads)."),
    T_base_cam: Path | None = typer.Option(None, "--T-base-cam", help="Pose file of T_base_cam (for --scene)."),
    boxes: Path | None = typer.Option(None, "--boxes", help="Obstacle boxes JSON (base frame)."),
    two_hands: bool = typer.Option(False, "--two-hands", help="Both hands on the rim (closed chain; PR2)."),
    budget_s: float | None = typer.Option(None, "--budget-s", help="Planning budget per trajectory (s)."),
    seed: int = typer.Option(0, "--seed", help="Seed of every random draw."),
    planner: str | None = typer.Option(None, "--planner", help="OMPL planner for free motions."),
    method: str | None = typer.Option(None, "--method", help="auto | continuation | cbirrt | ompl_projected."),
    template: str = typer.Option("valve", "--template", help="Alignment template giving rim radius and grasps."),
) -> None:
    """Plan approach, turn, return and retreat for a valve; write plan.json, plan.png and a ROS 2 bag."""
    import math

    import yaml

    from planning.collision import read_boxes
    from planning.export import write_plan_bag, write_plan_json
    from planning.plot import plot_plan
    from planning.robots import load_robot
    from planning.tasks.valve import plan_valve, valve_constraints, valve_scene
    from planning.validate import dense_check

    cfg = ctx.obj.config(
        {
            "planning": {
                "robot": robot,
                "turn_deg": turn_deg,
                "budget_s": budget_s,
                "planner": planner,
                "constrained_method": method,
            }
        }
    )
    pc = cfg.planning
    if not math.isfinite(pc.turn_deg):
        raise ValueError(f"--turn-deg must be finite, got {pc.turn_deg}")
    pose = _read_pose(valve_pose, "valve pose")
    T_bc = _read_pose(T_base_cam, "T_base_cam").T if T_base_cam is not None else None
    T_base_valve = pose.T
    if pose.parent == "cam":
        if T_bc is None:
            raise ValueError(f"{valve_pose}: the pose is T_cam_{pose.child}; give --T-base-cam to place it in the base")
        T_base_valve = T_bc @ pose.T
    cloud = None
    if scene is not None:
        from datasets import load_cloud

        cloud = load_cloud(scene)
        if T_bc is None and cloud.frame != "base":
            raise ValueError(f"{scene}: the cloud is in frame '{cloud.frame}'; give --T-base-cam")
    box_list = read_boxes(boxes) if boxes is not None else []
    rm = load_robot(pc.robot)
    valve = valve_spec_from_template(template, pregrasp_offset_m=pc.pregrasp_offset_m)
    sc = valve_scene(
        rm,
        T_base_valve,
        valve,
        scene_cloud=cloud,
        T_base_cam=T_bc,
        boxes=box_list,
        voxel_m=pc.voxel_m,
        exclude_margin_m=pc.exclude_margin_m,
    )
    turn_rad = math.radians(pc.turn_deg)
    with console.status(f"planning the valve turn for {rm.name}..."):
        plan = plan_valve(
            rm,
            T_base_valve,
            valve,
            turn_rad=turn_rad,
            two_hands=two_hands,
            budget_s=pc.budget_s,
            seed=seed,
            planner=pc.planner,
            constrained_method=pc.constrained_method,
            velocity_scale=pc.velocity_scale,
            accel_scale=pc.accel_scale,
            ik_restarts=pc.ik_restarts,
            scene=sc,
        )
    out.mkdir(parents=True, exist_ok=True)
    write_plan_json(out / "plan.json", plan)
    write_plan_bag(out / "plan_bag", plan, storage=pc.bag_storage)
    plot_plan(
        plan, rm, out / "plan.png", T_base_valve=T_base_valve, rim_radius_m=valve.rim_radius_m, scene=sc, boxes=box_list
    )
    cfg_path = out / "config.yaml"
    tmp = cfg_path.with_suffix(".yaml.tmp")
    tmp.write_text(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
    tmp.replace(cfg_path)
    # Report the independent dense check next to the plan.
    cs = valve_constraints(rm, T_base_valve, valve, turn_rad, plan.meta["grasp_ids"], plan.meta["tool_frames"])
    from rich.table import Table

    tab = Table(
        title=f"valve plan: {rm.name}, turn {pc.turn_deg:g} deg, grasp {', '.join(plan.meta['grasp_names'])}"
        f" ({plan.meta['constrained_method']})"
    )
    for c in ("segment", "samples", "duration s", "planning s", "collision-free", "max err mm", "max err deg"):
        tab.add_column(c, justify="right")
    check = {}
    for seg, tp in zip(plan.segments, plan.planning_time_s):
        d = dense_check(rm, sc, seg.q, constraints=cs if seg.constrained else None)
        check[seg.name] = {
            "collision_free": d.collision_free,
            "max_err_mm": d.max_err_mm,
            "max_err_deg": d.max_err_deg,
            "n_checked": d.n_checked,
        }
        tab.add_row(
            seg.name,
            str(len(seg.t)),
            f"{seg.t[-1]:.2f}",
            f"{tp:.3f}",
            str(d.collision_free),
            f"{d.max_err_mm:.3f}",
            f"{d.max_err_deg:.3f}",
        )
    console.print(tab)
    write_json(out / "check.json", check)
    console.print(f"wrote {out}/plan.json, plan.png, plan_bag/, check.json, config.yaml")


def bench_plan_cmd(
    ctx: typer.Context,
    out: Path = typer.Option(..., "--out", help="Output folder (plan_bench.json, plan_bench.png)."),
    robot: str | None = typer.Option(None, "--robot", help="panda | ur5 | xarm7 | pr2."),
    samples: int | None = typer.Option(None, "--samples", help="Perturbed valve poses to draw."),
    seed: int = typer.Option(0, "--seed", help="Seed of the draws and the planners."),
    budget_s: float | None = typer.Option(None, "--budget-s", help="Planning budget per trajectory (s)."),
    two_hands: bool = typer.Option(False, "--two-hands", help="Both hands on the rim (PR2)."),
    turn_deg: float | None = typer.Option(None, "--turn-deg", help="Valve turn (degrees)."),
    workers: int | None = typer.Option(None, "--workers", help="Processes (default 1: the machine is shared)."),
    method: str | None = typer.Option(None, "--method", help="auto | continuation | cbirrt | ompl_projected."),
) -> None:
    """The seed's valve benchmark: N perturbed valve poses, IK-feasible ones planned, densely checked."""
    import yaml
    from rich.table import Table

    from planning.benchmark import plot_benchmark, run_benchmark

    cfg = ctx.obj.config(
        {
            "planning": {
                "robot": robot,
                "bench_samples": samples,
                "budget_s": budget_s,
                "turn_deg": turn_deg,
                "bench_workers": workers,
                "constrained_method": method,
            }
        }
    )
    pc = cfg.planning
    out.mkdir(parents=True, exist_ok=True)
    with progress(f"bench plan {pc.robot}{' two hands' if two_hands else ''}") as p:
        task = p.add_task(f"bench plan {pc.robot}", total=pc.bench_samples)
        summary, results = run_benchmark(
            pc.robot,
            samples=pc.bench_samples,
            seed=seed,
            budget_s=pc.budget_s,
            two_hands=two_hands,
            turn_deg=pc.turn_deg,
            workers=pc.bench_workers,
            method=pc.constrained_method,
            max_rotation_deg=pc.bench_max_rotation_deg,
            max_translation_m=pc.bench_max_translation_m,
            on_result=lambda r: p.advance(task),
        )
    write_json(out / "plan_bench.json", summary)
    write_json(out / "plan_bench_samples.json", [r.__dict__ for r in results])
    plot_benchmark(summary, results, out / "plan_bench.png")
    tmp = out / "config.yaml.tmp"
    tmp.write_text(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
    tmp.replace(out / "config.yaml")
    tab = Table(
        title=f"ugm bench plan: {pc.robot}{' two hands' if two_hands else ''}, seed {seed}, budget {pc.budget_s:g} s"
    )
    tab.add_column("metric")
    tab.add_column("value", justify="right")

    def f(x, fmt="{:.3f}"):
        return "n/a" if x is None else fmt.format(x)

    tab.add_row("samples / IK-feasible", f"{summary['samples']} / {summary['ik_feasible']}")
    tab.add_row("success rate", f(summary["success_rate"], "{:.1%}"))
    tab.add_row("time per trajectory median s", f(summary["time_s"]["median"]))
    tab.add_row("time per trajectory p95 s", f(summary["time_s"]["p95"]))
    tab.add_row("constraint err max mm", f(summary["constraint_err"]["max_mm"], "{:.4f}"))
    tab.add_row("constraint err max deg", f(summary["constraint_err"]["max_deg"], "{:.4f}"))
    tab.add_row("collision-free rate", f(summary["collision_free_rate"], "{:.1%}"))
    tab.add_row("constrained methods used", ", ".join(f"{k}: {v}" for k, v in summary["methods_used"].items()))
    console.print(tab)
    console.print(f"wrote {out}/plan_bench.json, plan_bench.png")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add this capability's commands to the root app and the `bench` group."""
    app.add_typer(plan_app, name="plan")
    bench_app.command("plan")(bench_plan_cmd)
