# One closed-loop episode: controller × terrain (parameters in sim/, robot/, terrain/, controller/).
name: control
