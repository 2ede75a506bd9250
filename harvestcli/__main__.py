from harvestcli.cli import main

raise SystemExit(main())
