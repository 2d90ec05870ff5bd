"""CLI commands of the planning capability (registered by ugm.cli): ``ugm plan valve`` and ``ugm bench plan``."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import console, progress, write_json

plan_app = typer.Typer(help="Plan constrained motions on real robot models (the valve task).", no_args_is_help=True)


def _valve_and_scene(valve_pose: Path, T_base_cam: Path | None, scene: Path | None):
    """``(T_base_valve, T_base_cam or None, scene cloud or None)`` from the pose files and the cloud file; a camera-
    frame valve pose or cloud needs ``--T-base-cam``."""
    from datasets import load_cloud
    from geometry import read_pose_file
    from ugm.tasks import TaskInputError

    pose = read_pose_file(valve_pose)
    T_bc = read_pose_file(T_base_cam).T if T_base_cam is not None else None
    T_base_valve = pose.T
    if pose.parent == "cam":
        if T_bc is None:
            raise TaskInputError(
                f"{valve_pose}: the pose is T_cam_{pose.child}; give --T-base-cam to place it in the base"
            )
        T_base_valve = T_bc @ pose.T
    cloud = load_cloud(scene) if scene is not None else None
    if cloud is not None and T_bc is None and cloud.frame != "base":
        raise TaskInputError(f"{scene}: the cloud is in frame '{cloud.frame}'; give --T-base-cam")
    return T_base_valve, T_bc, cloud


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
    from alignment.templates import get_template
    from planning.collision import read_boxes
    from planning.export import write_plan_bag, write_plan_json
    from planning.plot import plot_plan
    from planning.robots import load_robot
    from ugm.config import write_config
    from ugm.tasks import plan_valve_turn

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
    T_base_valve, T_bc, cloud = _valve_and_scene(valve_pose, T_base_cam, scene)
    box_list = read_boxes(boxes) if boxes is not None else []
    rm = load_robot(pc.robot)
    tpl = get_template(template)
    with console.status(f"planning the valve turn for {rm.name}..."):
        vp = plan_valve_turn(
            T_base_valve,
            settings=pc,
            template=tpl,
            robot=rm,
            scene_cloud=cloud,
            T_base_cam=T_bc,
            boxes=box_list,
            two_hands=two_hands,
            seed=seed,
        )
    plan = vp.plan
    out.mkdir(parents=True, exist_ok=True)
    write_plan_json(out / "plan.json", plan)
    write_plan_bag(out / "plan_bag", plan, storage=pc.bag_storage)
    plot_plan(
        plan,
        rm,
        out / "plan.png",
        T_base_valve=T_base_valve,
        rim_radius_m=vp.rim_radius_m,
        voxels=vp.voxels,
        boxes=box_list,
    )
    write_config(out / "config.yaml", cfg)
    _print_plan_table(vp, rm.name, pc.turn_deg)
    write_json(out / "check.json", vp.check_dict())
    console.print(f"wrote {out}/plan.json, plan.png, plan_bag/, check.json, config.yaml")


def _print_plan_table(vp, robot_name: str, turn_deg: float) -> None:
    """Per segment: samples, duration, planning time, and the dense check's verdict."""
    from rich.table import Table

    plan = vp.plan
    tab = Table(
        title=f"valve plan: {robot_name}, turn {turn_deg:g} deg, grasp {', '.join(plan.info.grasp_names)}"
        f" ({plan.info.constrained_method})"
    )
    for c in ("segment", "samples", "duration s", "planning s", "collision-free", "max err mm", "max err deg"):
        tab.add_column(c, justify="right")
    for seg, tp in zip(plan.segments, plan.planning_time_s):
        d = vp.check[seg.name]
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
    from rich.table import Table

    from planning.benchmark import plot_benchmark, run_benchmark
    from ugm.config import write_config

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
    write_config(out / "config.yaml", cfg)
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
