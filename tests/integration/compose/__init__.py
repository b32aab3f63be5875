"""The docker-compose stack: static checks of docker-compose.yml, a local launcher, the suite."""
