"""Navigation: the autopilot that flies the paper's §7 strategy on what vision and the estimators
measure (:mod:`gcs.nav.autopilot`), and the flow-balancing law it steers by
(:mod:`gcs.nav.balance`). Pure: no I/O; the station and the evaluation call it at the control rate.
"""
