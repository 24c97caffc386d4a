"""fbnav fusion layer: shared contracts and pure estimation code.

This package is the bottom of the dependency graph (``vision`` and ``logs`` import it, never the
reverse) and stays pure computation: numpy, filterpy, gtsam and pymap3d only, no cv2, pymavlink or
mcap. It owns the contracts every other part shares:

- :mod:`fusion.types`      samples, vision fixes, navigation solutions, diagnostics records;
- :mod:`fusion.localizer`  the ``Localizer`` protocol and its search prior;
- :mod:`fusion.config`     the run configuration schema (one TOML file);
- :mod:`fusion.kinematics` air data and airspeed-heading dead-reckoning kinematics;
- :mod:`fusion.metrics`    horizontal error statistics, NEES and ellipse coverage;
- :mod:`fusion.geodesy`    lat/lon <-> local NED through pymap3d;
- :mod:`fusion.rotations`  aerospace ZYX Euler angles <-> ``nav_R_body``.

and the estimator:

- :mod:`fusion.ekf`        state, process model and noise, the production EKF step;
- :mod:`fusion.models`     one measurement model per source (vision fix, GPS position/velocity);
- :mod:`fusion.gating`     Mahalanobis gate, the diagnostics record, sustained-rejection detection;
- :mod:`fusion.history`    state history and re-propagation for fixes fused at capture time;
- :mod:`fusion.navigator`  the embedded step API (``Navigator.step(sample) -> NavSolution``);
- :mod:`fusion.filterpy_ref` the same filter through filterpy (the reference implementation);
- :mod:`fusion.bench`      ``fbnav bench filter``.

Frames and units are fixed once in ``docs/conventions.md``.
"""
