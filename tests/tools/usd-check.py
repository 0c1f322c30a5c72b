"""Runs every validator of Pixar's USD (usdchecker's rules) on a stage, for example a .usdz,
and prints one line per issue, then the count; exits 1 when there is any."""

import sys

from pxr import Usd, UsdValidation

stage = Usd.Stage.Open(sys.argv[1])
registry = UsdValidation.ValidationRegistry()
context = UsdValidation.ValidationContext(registry.GetOrLoadAllValidators())
issues = context.Validate(stage)
for issue in issues:
    print(f"{issue.GetType()} {issue.GetName()}: {issue.GetMessage()}")
print(f"{len(issues)} issues")
sys.exit(1 if issues else 0)
