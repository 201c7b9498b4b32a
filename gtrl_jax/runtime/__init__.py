"""The robot runtime: what a robot needs to run an exported policy, with numpy alone.

    policy_file        the policy-file format (.npz: float32 arrays + JSON metadata), read and validated
    weight_folding     the exported weights rearranged once at load for the fast pass
    inference          the fast numpy forward pass (`load(path).act(...)`)
    reference_forward  the same function written plainly in float64, read top to bottom
    robot              the fail-safe control loop (stale or bad readings -> zero velocity)
    frame_stack        the image observation's frame-stack rule, shared with the env, the
                       replay and the demonstration datasets (imports nothing)

The encoder of a policy file is found by its kind name in gtrl_jax/encoders' registry, whose
files hold each encoder's metadata checks, folding and fast forward pass. Nothing here, and
nothing of gtrl_jax/encoders that these files import, imports jax, flax or gtrl_common: a robot
installs the project without extras, or copies gtrl_jax/__init__.py, gtrl_jax/runtime/ and
gtrl_jax/encoders/.
"""
