from xres.cli import main

main()
