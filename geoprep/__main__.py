from geoprep.cli import main

main()
