"""The furniture and object catalogue of the synthetic navigation rooms (src/envs/nav_generator.py):
per AI2-THOR room type, the classes typical of it (several shared across types, SAVN's target
classes among them) with their sizes and placement rules."""
from __future__ import annotations

# Catalogue, sizes in voxels (across x along-wall, depth, height in layers). kind: floor items
# stand on the floor (wall=True: against a wall); "on" items sit on a support; "wall" items hang.
F, O, W = "floor", "on", "wall"
CATALOGUE = {
    "kitchen": [
        (F, "CounterTop", (6, 10), (4, 4), 9, (1, 2), True), (F, "Fridge", (4, 6), (4, 5), 18, (1, 1), True),
        (F, "GarbageCan", (2, 2), (2, 2), 4, (1, 1), True), (F, "DiningTable", (4, 6), (4, 6), 7, (0, 1), False),
        (O, "Toaster", (2, 2), (1, 1), 2, (1, 1), ("CounterTop",)),
        (O, "Microwave", (3, 3), (2, 3), 3, (1, 1), ("CounterTop",)),
        (O, "CoffeeMachine", (2, 2), (2, 2), 4, (1, 1), ("CounterTop",)),
        (O, "Bowl", (1, 1), (1, 1), 1, (1, 2), ("CounterTop", "DiningTable")),
        (O, "Apple", (1, 1), (1, 1), 1, (0, 2), ("DiningTable", "CounterTop")),
        (W, "Window", (4, 6), (1, 1), (10, 16), (0, 1), None),
        (W, "LightSwitch", (1, 1), (1, 1), (12, 13), (1, 1), None)],
    "living_room": [
        (F, "Sofa", (8, 12), (4, 6), 5, (1, 1), True), (F, "ArmChair", (4, 6), (4, 6), 5, (0, 1), True),
        (F, "CoffeeTable", (4, 6), (2, 4), 4, (1, 1), False), (F, "TVStand", (6, 8), (2, 4), 5, (1, 1), True),
        (F, "GarbageCan", (2, 2), (2, 2), 4, (1, 1), True), (F, "HousePlant", (2, 2), (2, 2), 8, (0, 1), True),
        (O, "Television", (4, 5), (1, 1), 5, (1, 1), ("TVStand",)),
        (O, "Laptop", (2, 3), (2, 2), 2, (1, 1), ("CoffeeTable", "Sofa")),
        (O, "Pillow", (2, 3), (1, 2), 3, (1, 2), ("Sofa", "ArmChair")),
        (O, "Bowl", (1, 1), (1, 1), 1, (1, 1), ("CoffeeTable", "TVStand")),
        (W, "Painting", (4, 6), (1, 1), (11, 16), (0, 1), None),
        (W, "LightSwitch", (1, 1), (1, 1), (12, 13), (1, 1), None)],
    "bedroom": [
        (F, "Bed", (8, 10), (10, 12), 6, (1, 1), True), (F, "Dresser", (6, 8), (4, 4), 9, (0, 1), True),
        (F, "SideTable", (2, 4), (2, 4), 6, (1, 2), True), (F, "Desk", (6, 8), (4, 4), 7, (0, 1), True),
        (F, "HousePlant", (2, 2), (2, 2), 8, (1, 1), True),
        (O, "Lamp", (1, 2), (1, 2), 5, (1, 1), ("SideTable", "Dresser", "Desk")),
        (O, "AlarmClock", (1, 1), (1, 1), 1, (1, 1), ("SideTable", "Dresser", "Desk")),
        (O, "Book", (1, 2), (1, 2), 1, (1, 2), ("Bed", "SideTable", "Desk", "Dresser")),
        (O, "Pillow", (2, 3), (1, 2), 2, (1, 2), ("Bed",)),
        (O, "Laptop", (2, 3), (2, 2), 2, (0, 1), ("Desk", "Bed")),
        (W, "Painting", (4, 6), (1, 1), (11, 16), (0, 1), None), (W, "Window", (4, 6), (1, 1), (10, 16), (0, 1), None),
        (W, "LightSwitch", (1, 1), (1, 1), (12, 13), (1, 1), None)],
    "bathroom": [
        (F, "Toilet", (3, 4), (5, 5), 5, (1, 1), True), (F, "Bathtub", (10, 12), (5, 6), 6, (0, 1), True),
        (F, "CounterTop", (4, 8), (4, 4), 9, (1, 1), True), (F, "GarbageCan", (2, 2), (2, 2), 4, (0, 1), True),
        (O, "Sink", (3, 3), (2, 3), 1, (1, 1), ("CounterTop",)),
        (O, "SoapBottle", (1, 1), (1, 1), 2, (1, 2), ("CounterTop", "Bathtub")),
        (O, "ToiletPaper", (1, 1), (1, 1), 1, (1, 1), ("Toilet", "CounterTop")),
        (W, "Mirror", (4, 5), (1, 1), (12, 18), (0, 1), None), (W, "Towel", (3, 4), (1, 1), (9, 14), (0, 1), None),
        (W, "LightSwitch", (1, 1), (1, 1), (12, 13), (1, 1), None)],
}
SURFACES = ("Wall", "Floor")
ALL_CLASSES = tuple(sorted({item[1] for items in CATALOGUE.values() for item in items}))
