from sidechannel.cli import main

main()
