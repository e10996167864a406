from mitsuba_airlight.tools.cli import main

raise SystemExit(main())
