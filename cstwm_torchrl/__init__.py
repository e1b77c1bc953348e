"""cstwm_torchrl: CST-WM as a TorchRL extension."""
