# stage=preferences (pipeline/stages/preferences.py): the +experiment=preferences multiruns under `root`, read as
# paired contrasts between two operator preferences (keys of controller.guidance.preferences) per answerer.
root: ${paths.root}/outputs/preferences
contrast: [hurry, fragile]   # [the faster one, the gentler one]
