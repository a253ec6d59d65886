"""`twin info [--json]`: print the hand."""
from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="print the hand: DOF, limits, taxels per link and module, tokens")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--variant", default="uskin_4mm", choices=["uskin_4mm", "uskin_2p5mm", "uskin_4mm_left"])
    p.add_argument("--layout", default="xela_models", choices=["xela_models", "r2c", "left"])
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from twin.hand import load_hand

    spec = load_hand(variant=args.variant, layout=args.layout)
    s = spec.summary()
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    side = "left" if s["variant"].endswith("_left") else "right"
    print(f"Allegro Hand v4 ({side}) + XELA uSkin — variant {s['variant']}")
    print(f"URDF   {s['urdf']}")
    print(f"layout {s['layout']}")
    print(f"{s['dof']} DOF:")
    print(f"  {'joint':<11} {'lower':>7} {'upper':>7} {'home':>7} {'tau_max':>8}  (rad, N·m)")
    for j in s["joints"]:
        print(f"  {j['name']:<11} {j['lower_rad']:7.3f} {j['upper_rad']:7.3f} {j['home_rad']:7.3f} {j['torque_limit_Nm']:8.4f}")
    print(f"{s['taxels']} taxels ({s['tactile_values']} values):")
    order = kinematic_link_order(spec)
    for link, n in sorted(s["taxels_per_link"].items(), key=lambda kv: order.get(kv[0], len(order))):
        print(f"  {link:<11} {n:4d}")
    print("modules:")
    for m in s["modules"]:
        print(f"  {m['module_id']}  {m['type']:<7} {m['link']:<11} {m['taxels']:3d} taxels")
    alive = sum(t["alive"] for t in s["tokens"])
    print(f"{len(s['tokens'])} ViT tokens x 48 = {s['token_values']} values ({alive} alive):")
    for t in s["tokens"]:
        print(f"  {t['name']:<18} module {t['module_id']}{'' if t['alive'] else '  (dead)'}")
    from twin.assets import CONFIG_KINDS, asset_dir

    print("shipped configs (by name or path; `twin configs` lists them):")
    for kind in CONFIG_KINDS:
        print(f"  {kind:<11} {asset_dir(kind)}")
    return 0


def kinematic_link_order(spec) -> dict[str, int]:
    """Rank of each URDF link in kinematic order: the root (palm) first, then depth-first along the
    fingers, children in joint order (index base to tip, middle, ring, thumb)."""
    from twin.hand.spec import _parse_urdf

    joints, links = _parse_urdf(spec.urdf_path)
    rank_of_joint = {name: i for i, name in enumerate(spec.joint_names)}
    children: dict[str, list[tuple[int, str]]] = {}
    for k, (name, j) in enumerate(joints.items()):
        children.setdefault(j["parent"], []).append((rank_of_joint.get(name, len(rank_of_joint) + k), j["child"]))
    roots = sorted(links - {j["child"] for j in joints.values()})
    order: dict[str, int] = {}
    stack = list(reversed(roots))
    while stack:
        link = stack.pop()
        order.setdefault(link, len(order))
        stack.extend(c for _, c in sorted(children.get(link, []), reverse=True))
    return order
