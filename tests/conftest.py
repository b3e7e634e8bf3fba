"""Test session set-up: importing the package first sets its OpenMP wait policy before torch loads."""

import gsff_plugin  # noqa: F401  (sets OMP_WAIT_POLICY=PASSIVE unless the environment says otherwise)
