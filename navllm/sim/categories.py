"""Object categories (HM3D v1 ObjectNav goals) and the semantic ids used in every mask."""

CATEGORIES = ("chair", "sofa", "plant", "bed", "toilet", "tv_monitor")
NUM_CATEGORIES = len(CATEGORIES)  # goal categories 0..5
CHAIR, SOFA, PLANT, BED, TOILET, TV_MONITOR = range(NUM_CATEGORIES)
OTHER = 6  # distractor furniture (tables, cabinets, shelves)
BACKGROUND = -1  # walls, floors, ceiling

CATEGORY_IDS = {name: i for i, name in enumerate(CATEGORIES)}
