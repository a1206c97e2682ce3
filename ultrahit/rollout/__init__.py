"""Rolling a policy out in the scanning environment: one scan (``run_scan``) and the expert's
demonstrations (``ultrahit generate``)."""
