from ugm.cli import main

main()
