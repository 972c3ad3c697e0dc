# The emulator's interpreter (codegen/unixport.py builds the 32-bit unix port with it): the
# firmware frozen in by the same manifest a product build uses, with the emulated board,
# plus the emulated radio module that stands in for the port's missing `bluetooth`.
include("../../firmware/manifest.py", board="emu")
module("bluetooth.py")
