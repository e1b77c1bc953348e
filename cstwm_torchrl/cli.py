"""The ``cstwm`` command.

    cstwm model-info --preset paper                  # CST-WM at the paper's size
    cstwm model-info --preset paper --variant nwm    # the adapted NWM at CDiT-XL/2 size
    cstwm model-info --preset cpu --variant no_mask --json

``model-info`` prints the card of a transition configuration
(:func:`cstwm_torchrl.world_model.transition.model_card`): parameters, evidence-head parameters,
GFLOPs per sample per denoising pass (and with the step context reused), and the
measured max |dE/da| and max |dE/dO . v| on a random input.
"""

from __future__ import annotations

import argparse
import json
import sys


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="cstwm", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    info = commands.add_parser("model-info", help="parameters, FLOPs and structure Jacobians of a transition")
    from cstwm_torchrl.world_model.transition import VARIANTS

    info.add_argument("--preset", default="cpu", choices=["cpu", "paper"])
    info.add_argument("--variant", default="full", choices=list(VARIANTS))
    info.add_argument("--json", action="store_true", help="print the card as JSON")
    info.add_argument("--no-jacobians", action="store_true", help="skip the autograd Jacobians (slow at paper size)")
    args = parser.parse_args(argv)


    from cstwm_torchrl.world_model.transition import TransitionConfig, format_card, model_card

    card = model_card(TransitionConfig.preset(args.preset, args.variant), jacobians=not args.no_jacobians)
    card["preset"] = args.preset
    print(json.dumps(card, indent=1) if args.json else format_card(card))
    return 0


if __name__ == "__main__":
    sys.exit(main())
