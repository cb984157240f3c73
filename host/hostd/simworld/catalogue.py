"""The names of the simulated objects and what each one stresses, for `--help` and config checks.

Plain data with no imports, so the CLI can list the choices without loading numpy or Open3D;
`hostd.simworld.objects` builds each name and checks that the two lists agree.
"""

# name -> what it stresses, in the order `--help` lists them; `gear` is the default.
OBJECT_INFO: dict[str, str] = {
    "gear": "nearly convex machined gear (the reference)",
    "spokes": "thin parts: 2-4 mm spokes of an upright wheel",
    "lattice": "thin parts: a wire-frame cube of 3 mm bars, seen through several layers",
    "chair": "thin parts: 4 mm legs, 3 mm stretchers and back slats",
    "cup": "concavity: a mug's inside seen from above, a handle with a hole",
    "bowl": "concavity: a wide bowl on a foot ring",
    "assembly": "occlusion: posts in front of a gear in front of a bracket wall",
    "texture": "fine texture: 1 mm printed checker, stripes and dots",
    "glossy": "glossy paint: a strong highlight that moves with the view",
}
OBJECT_NAMES = tuple(OBJECT_INFO)
