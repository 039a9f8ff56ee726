"""Model identification: fit the arm and the muscle to what a plant did (ROS-free).

* :mod:`.records` loads a record folder as the monitor writes it (tracking.csv,
  summary.json) into arrays on the plan's grid;
* :mod:`.simulate` runs a record's applied commands through the model as the
  plant does (RK4 substeps, exact force law, hard stops), from given states;
* :mod:`.parameters` names the parameters that can be fitted, their YAML keys and
  the excitation that pins each;
* :mod:`.fit` is the fit (valve lag on the pressure channel, then the arm on
  angle and velocity over short segments), its confidence intervals, residuals
  and the held-out check;
* :mod:`.excitation` designs a safe excitation (valve steps below the muscle's
  threshold, motor torque steps, short muscle pulses) checked in simulation;
* :mod:`.yardsticks` evaluates the plan's cost on what a throw did (J_exec) and
  builds the plant's true parameters for the oracle plan (J*).

Layer: beside execution and analysis; it uses model, throw and config.
"""
