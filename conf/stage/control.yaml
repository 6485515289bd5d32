# One closed-loop episode: controller × terrain (parameters in sim/, robot/, terrain/, controller/).
name: control
# Tracking and the end-of-job summary (pipeline.tracking.mlflow, pipeline.results.summary):
run_name: control/${controller.name}/${terrain.name}/s${seed}-r${repeat}
tracked_groups: [sim, robot, terrain, controller, compare]   # config groups logged as MLflow params, with the controller's own
headline: [success, time_to_goal_s, final_x, penalty_physical, max_abs_pitch, max_abs_az, wall_solve_ms_median, adapt_applied]   # metrics (fnmatch patterns) the summary shows first
