# Loss ablation of the neural kinematics (ablation/ for types, seeds, horizon).
name: ablation
