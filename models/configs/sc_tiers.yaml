# Default hazard tiers for SC-mIoU (safety-critical mIoU).
#
# THIS IS THIS PROJECT'S OWN CHOICE. The paper ("Generative Semantic Scene Completion") reports
# SC-mIoU but does not publish its tiers or weights, so these numbers will not reproduce the
# paper's SC-mIoU values (SCPNet 32.5, SCPNet + S2D2 35.2 on val); they are for comparing runs
# scored by this project. Pass your own file with `gssc eval --sc-tiers FILE`.
#
# SC-mIoU = sum_c w_c * IoU_c / sum_c w_c over the 19 classes (train ids 1..19); w_c is the weight
# of the tier the class is in. Every class 1..19 must appear in exactly one tier; class names are
# the SemanticKITTI names of models.semkitti.CLASS_NAMES.
#
# Rationale: harm to a person outweighs harm to a vehicle, which outweighs hitting a fixed object,
# which outweighs mislabelling ground or background that a planner does not collide with.
tiers:
  - name: vulnerable-road-users     # unprotected people: a miss can kill
    weight: 4.0
    classes: [person, bicyclist, motorcyclist]
  - name: vehicles                  # moving or movable traffic participants
    weight: 3.0
    classes: [car, bicycle, motorcycle, truck, other-vehicle]
  - name: fixed-obstacles           # thin or small static obstacles that bound free space
    weight: 2.0
    classes: [pole, traffic-sign, trunk, fence]
  - name: ground-and-background     # drivable / walkable surfaces and large background
    weight: 1.0
    classes: [road, parking, sidewalk, other-ground, building, vegetation, terrain]
