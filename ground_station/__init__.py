"""The ground station: Zenoh subscriber, flight log, plots, reports and exports."""
