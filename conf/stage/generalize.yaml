# One episode on the generalisation course (generalize.course), per-height results and Fig. 7.
name: generalize
