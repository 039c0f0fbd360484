"""``sdlmvs mesh WS -o mesh.ply``: TSDF (default) or Poisson mesh as PLY, OBJ or GLB."""
from __future__ import annotations

from pathlib import Path

ORDER = 42


def register(subparsers) -> None:
    from ..fusion import FusionOptions
    from ..mesh import MeshOptions
    from .fuse import add_fusion_arguments

    d = MeshOptions()
    p = subparsers.add_parser("mesh", help="surface mesh from the depth maps (TSDF) or the fused cloud (Poisson)",
                              description=__doc__.splitlines()[0])
    p.add_argument("ws", type=Path, help="dense workspace: WS or WS/dense")
    p.add_argument("-o", "--output", type=Path, required=True,
                   help="output .ply (a .glb is written beside it), .obj or .glb")
    p.add_argument("--method", choices=["tsdf", "poisson"], default=d.method)
    p.add_argument("--voxel", type=float, default=None, help="TSDF voxel size in metres (default: GSD-based)")
    p.add_argument("--voxel-gsd-factor", type=float, default=d.voxel_gsd_factor,
                   help="default voxel = this x the depth-map GSD")
    p.add_argument("--poisson-depth", type=int, default=d.poisson_depth, help="Poisson octree depth")
    p.add_argument("--density-quantile", type=float, default=d.density_quantile,
                   help="Poisson: trim this fraction of the lowest-density vertices")
    p.add_argument("--points", type=Path, default=None, help="Poisson: a fused .ply (default: fuse now)")
    p.add_argument("--no-glb", action="store_true", help="with a .ply output, do not also write .glb")
    add_fusion_arguments(p, FusionOptions())
    p.set_defaults(func=run)


def run(args) -> int:
    from ..mesh import MeshOptions, mesh
    from .fuse import fusion_options

    result = mesh(args.ws, args.output, MeshOptions(
        method=args.method, voxel_size=args.voxel, voxel_gsd_factor=args.voxel_gsd_factor,
        poisson_depth=args.poisson_depth, density_quantile=args.density_quantile, points=args.points,
        fusion=fusion_options(args), also_glb=not args.no_glb))
    print(f"{result.n_triangles} triangles -> {result.path}" + (f" and {result.glb}" if result.glb else ""))
    return 0
