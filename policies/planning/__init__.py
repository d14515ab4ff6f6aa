"""What the solver baselines and the distilled allocator plan with, in one neutral place.

No policy lives here: each module is a piece of reasoning that more than one policy
shares, so a policy imports it from here rather than from another policy.

- `margins`: the reserve, the margins and the charge thresholds (`GreedyConfig`, greedy's
  values, which every planner takes by default) and the solvers' `RoutingConfig`.
- `legs`: one leg's duration for scalars, and the airspeed and power a speed level plans with.
- `starts`: when, where and with what charge each vehicle is expected free
  (`expected_start`), and the record a policy keeps of what it told a vehicle (`Commitment`).
- `routing`: the rolling-horizon routing instance of an epoch (`build_instance`) and the
  reading of a route back into the action a vehicle starts now.
- `idle`: greedy's rule for a free vehicle without a task (charge, top up, land or hold).
- `slack`: the slack rule that picks cruise or fast for a leg planned at fast.
"""
