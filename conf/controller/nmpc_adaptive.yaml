# Language-guided terrain-adaptive NMPC (Sec. III-D, Algorithm 1): the fixed NMPC's problem and λ_0,
# plus operator guidance. The regulator is chosen with llm=… (rules | qwen_plus | openai_compatible),
# the editable set and the safety gate with adapt=….
defaults:
  - nmpc_fixed
  - _self_

name: nmpc_adaptive
kind: nmpc_adaptive  # which controller make_controller builds (name: the method's label)
tracked_groups: [model, llm, adapt]   # the config groups it reads, logged as MLflow params with the stage's
guidance:
  on_class:     # the operator's instruction for the terrain class ahead: at t = 0 and on every class change
    flat: "Drive efficiently towards the goal on flat ground."
    ascend: "Climb the step steadily: keep the pitch moderate and both flipper pairs in contact."
    descend: "Descend the stairs gently, avoid impacts."
  hold_cycles: 3  # a new class counts once it persists this many control cycles
  max_pitch_rad: 0.15  # and only while |pitch| ≤ this: no instruction mid-climb or mid-descent
  edits: true     # false: the instructions and freezes without the regulator (λ stays λ_0; attribution)
  schedule: []    # extra timed instructions, e.g. [{at_s: 4.0, text: "slow down, people ahead"}]
  preference: null   # a key of `preferences`: the operator's preference, added to every class instruction
  preferences:       # (+experiment=preferences: what the class does not say; the words a regulator must read)
    hurry: "We are late: drive as fast as is safe."
    fragile: "Fragile payload: avoid every shock."
