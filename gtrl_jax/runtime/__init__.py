"""The robot runtime: what a robot needs to run an exported policy, with numpy alone.

    policy_file        the policy-file format (.npz: float32 arrays + JSON metadata), read and validated
    weight_folding     the exported weights rearranged once at load for the fast pass
    inference          the fast numpy forward pass (`load(path).act(...)`)
    reference_forward  the same function written plainly in float64, read top to bottom
    robot              the fail-safe control loop (stale or bad readings -> zero velocity)
    frame_stack        the image observation's frame-stack rule, shared with the env, the
                       replay and the demonstration datasets (imports nothing)

Nothing here imports jax, flax or any other package of this project: a robot may also copy
these files side by side and import them by their bare names.
"""
