"""``grape-yield params``: print the parameter schema or a params-file with the defaults."""

NAME = "params"
HELP = "list every parameter (name, type, default, range, description) or dump a --params-file"


def add_arguments(p):
    p.add_argument("--yaml", action="store_true", help="print a ROS --params-file with the defaults")
    p.add_argument("--params-file", help="show the values a params-file gives instead of the defaults")
    p.add_argument("--profile", choices=("note10", "azure_kinect"), help="the defaults of this sensor profile")


def run(args) -> int:
    from ..core.params import PipelineParams, all_specs, dump_params_file, load_params_file, profile_defaults

    if args.params_file:
        params = load_params_file(args.params_file)
    elif args.profile:
        params = profile_defaults(args.profile)
    else:
        params = PipelineParams.defaults()
    if args.yaml:
        if args.profile:
            print(f"# Parameters for the {args.profile} profile (ROS --params-file format), one entry per stage.\n"
                  f"# Regenerate: grape-yield params --yaml --profile {args.profile}; "
                  f"descriptions: grape-yield params")
        print(dump_params_file(params, extra={"profile": args.profile} if args.profile else None), end="")
        return 0
    flat = params.to_flat()
    for name, spec in all_specs().items():
        unit = f" {spec.unit}" if spec.unit else ""
        print(f"{name} = {flat[name]!r}{unit}  ({spec.allowed()})\n    {spec.description}")
    return 0
